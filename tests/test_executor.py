"""The Ray executor: collect, eval and fidelity cells as tasks on a two-node Ray cluster (started
here, on this machine) give the rows of a ``jobs=1`` run on the same seeds; no Ray is a clear
ImportError; bad executor names are one-line errors."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from fwm_gym.cli import main  # noqa: E402
from fwm_gym.experiments.data import collect, load_dataset  # noqa: E402
from fwm_gym.experiments.evaluate import run_grid  # noqa: E402
from fwm_gym.experiments.executor import import_ray, open_executor  # noqa: E402
from fwm_gym.experiments.fidelity import run_fidelity  # noqa: E402

_STORE = 80 * 1024**2  # object store per node (Ray's floor is 75 MiB)


@pytest.fixture(scope="module")
def cluster():
    """A head and one worker node of one CPU each, this process connected to them."""
    from ray.cluster_utils import Cluster

    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": _STORE, "include_dashboard": False})
    nodes.add_node(num_cpus=1, object_store_memory=_STORE)
    ray.init(address=nodes.address, logging_level="WARNING", log_to_driver=False)
    nodes.wait_for_nodes()
    try:
        yield nodes
    finally:
        ray.shutdown()
        nodes.shutdown()


def _same(a, b):
    """Equal, NaN equal to NaN."""
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def _rows_equal(a, b, timed):
    """The same rows in the same order, the timing columns (starting ``timed``) left out."""
    a, b = ([{k: v for k, v in r.items() if not k.startswith(timed)} for r in rows] for rows in (a, b))
    return len(a) == len(b) > 0 and all(x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x) for x, y in zip(a, b))


def test_the_cluster_has_two_nodes_and_tasks_run_on_it(cluster):
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2 and ray.cluster_resources()["CPU"] == 2
    with open_executor("ray") as pool:
        assert pool.kind == "ray" and pool.workers == 2 and not pool.shared_files
        assert [f.result() for f in [pool.submit(math.factorial, n) for n in (3, 4, 5)]] == [6, 24, 120]
        with pytest.raises(ValueError, match="math domain error"):  # a task's error is its own type here
            pool.submit(math.sqrt, -1.0).result()
    assert ray.is_initialized()  # attached to the caller's Ray: left running


def test_collect_on_ray_is_the_serial_dataset(cluster, tmp_path):
    serial = load_dataset(collect("robot", 5, 2, 2, tmp_path / "s", shard_size=2, progress=False))
    remote = load_dataset(collect("robot", 5, 2, 2, tmp_path / "r", shard_size=2, progress=False, executor="ray"))
    for key in ("frames", "actions", "states", "safe", "seeds", "split", "latents"):
        assert np.array_equal(getattr(serial, key), getattr(remote, key)), key
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == ["manifest.json", "shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]


def test_eval_on_ray_gives_the_rows_of_jobs_1(cluster, tmp_path):
    args = (["cartpole"], ["constant-velocity", "frozen"], [1, 2], [2, 3], 3)
    serial, serial_strips = run_grid(*args, progress=False, out=tmp_path / "s", jobs=1)
    remote, remote_strips = run_grid(*args, progress=False, out=tmp_path / "r", executor="ray")
    assert _rows_equal(serial, remote, "seconds")
    assert serial_strips.keys() == remote_strips.keys() and all(np.array_equal(serial_strips[k], remote_strips[k]) for k in serial_strips)
    assert len(list((tmp_path / "r" / "cells").glob("*.npz"))) == 4
    assert sorted(p.name for p in (tmp_path / "r" / "splits").glob("*.npy")) == sorted(p.name for p in (tmp_path / "s" / "splits").glob("*.npy"))
    # Without an out folder (nothing kept) the rows are the same too.
    bare, _ = run_grid(["cartpole"], ["constant-velocity"], [2], [2, 3], 3, progress=False, executor="ray")
    assert _rows_equal([r for r in serial if r["predictor"] == "constant-velocity" and r["m"] == 2], bare, "seconds")


def test_fidelity_on_ray_gives_the_rows_of_jobs_1(cluster, tmp_path):
    kwargs = dict(n_starts=3, m=2, k=3, batch=2, resamples=20)
    worlds, policies, predictors = ["cartpole"], ["random", "controller"], ["frozen"]
    serial = run_fidelity(worlds, policies, predictors, **kwargs)
    remote = run_fidelity(worlds, policies, predictors, cache=tmp_path, executor="ray", **kwargs)
    assert _rows_equal(serial.rows, remote.rows, "s_per_step")
    assert len(list(tmp_path.glob("*.npz"))) == 2 and remote.settings["executor"] == "ray"


def test_an_address_where_no_ray_listens_is_a_one_line_error(monkeypatch):
    import socket

    monkeypatch.setattr(ray, "is_initialized", lambda: False)  # as a fresh process (the cluster fixture may be up)
    with socket.socket() as free:  # a port that nothing listens on
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}", "nowhere"):
        with pytest.raises(ValueError, match="No Ray cluster answers|Expected a Ray address") as exc, open_executor("ray", address=address):
            pass
        assert "\n" not in str(exc.value)


def test_no_ray_is_an_import_error_naming_the_pip_command(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'fwm-gym\[ray\]'"):
        import_ray()
    argv = ["eval", "--worlds", "cartpole", "--predictors", "frozen", "--m", "1", "--k", "1", "--sequences", "1"]
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--executor", "ray", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "pip install 'fwm-gym[ray]'" in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("command", ["collect --world robot --out OUT", "eval --out OUT", "fidelity --out OUT"])
def test_an_unknown_executor_exits_2(command, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*command.replace("OUT", str(tmp_path)).split(), "--executor", "dask"])
    assert exc.value.code == 2 and "--executor" in capsys.readouterr().err


def test_the_library_refuses_an_unknown_executor(tmp_path):
    with pytest.raises(ValueError, match="Expected executor"):
        run_grid(["cartpole"], ["frozen"], [1], [1], 1, progress=False, executor="dask")
    with pytest.raises(ValueError, match="Expected executor"):
        run_fidelity(["cartpole"], ["random"], ["frozen"], n_starts=1, m=1, k=1, executor="dask")
    with pytest.raises(ValueError, match="Expected executor"):
        collect("robot", 1, 1, 1, tmp_path, progress=False, executor="dask")
