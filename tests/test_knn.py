"""The kNN predictor over an experience bank, and its names in the registries."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.data.experience import ExperienceBank
from fwm_gym.experiments.data import collect
from fwm_gym.predict import KinematicPredictor, PredictionRequest, make_predictor
from fwm_gym.predict.knn import TARGETS, KNNPredictor
from fwm_gym.world.spec import load_spec

SPEC = load_spec("cartpole")


def _pushed(a: np.ndarray, x0: float = 75.0, v0: float = 0.0) -> np.ndarray:
    """A cart pushed by its actions: the motion changes by +-0.1 px a frame; the pole rides along."""
    v = v0 + np.cumsum(np.where(a == 1, 0.1, -0.1))
    x = x0 + np.concatenate([[0.0], np.cumsum(v[:-1])])
    return np.stack([np.stack([x, np.full(len(a), 80.0)], 1), np.stack([x + 0.5, np.full(len(a), 60.0)], 1)], 1)


@pytest.fixture(scope="module")
def bank():
    rng = np.random.default_rng(1)
    actions = [rng.integers(0, 2, 40) for _ in range(30)]
    return ExperienceBank(SPEC.object_names, SPEC.frame_size, [_pushed(a, 75 + 5 * rng.normal()) for a in actions], actions, seeds=range(30))


def test_knn_learns_the_pushed_dynamics_better_than_constant_velocity(bank):
    rng = np.random.default_rng(7)
    a = rng.integers(0, 2, 12)
    truth = _pushed(a, 70.0)
    errs = {"knn": [], "cv": []}
    for t in range(3, 11):
        req = PredictionRequest.for_world(SPEC, truth[: t + 1], list(a[: t + 1]))
        for key, p in (("knn", KNNPredictor(bank, k=4)), ("cv", KinematicPredictor("constant-velocity"))):
            errs[key].append(np.abs(p.predict([req])[0].xy[:, 0] - truth[t + 1, :, 0]).max())
    # The change of motion is +-0.1 by the action: the neighbours (same action) know it exactly.
    assert max(errs["knn"]) < 1e-6
    assert min(errs["cv"]) == pytest.approx(0.1, abs=1e-6)


def test_knn_targets_and_batch(bank):
    a = np.array([1, 1, 1, 1])
    req = PredictionRequest.for_world(SPEC, _pushed(a), list(a))
    got = {t: KNNPredictor(bank, k=3, target=t).predict([req, req]) for t in TARGETS}
    for preds in got.values():
        assert len(preds) == 2 and preds[0].fallback is None
        np.testing.assert_allclose(preds[0].xy, preds[1].xy)
        assert preds[0].stats["tokens_generated"] == 0
    with pytest.raises(ValueError, match="target among"):
        KNNPredictor(bank, target="nope")
    with pytest.raises(ValueError, match="k >= 1"):
        KNNPredictor(bank, k=0)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return collect("cartpole", 3, 3, 6, tmp_path_factory.mktemp("knn") / "cartpole", progress=False)


def test_names_in_make_predictor_and_resolve_predictor(data_dir):
    from fwm_gym.experiments.evaluate import resolve_predictor
    from fwm_gym.world.worlds import get_world

    spec = get_world("cartpole").world_spec
    p = make_predictor(f"knn:{data_dir}", spec)
    assert isinstance(p, KNNPredictor) and p.bank.source == str(data_dir)
    q = make_predictor("knn", spec, experience=str(data_dir), k=3, target="displacement")
    assert (q.k, q.target) == (3, "displacement")
    r = resolve_predictor(f"knn:{data_dir}", "cartpole", 4)
    assert isinstance(r, KNNPredictor) and r.bank.source == str(data_dir)
    with pytest.raises(ValueError, match="needs an experience bank"):
        make_predictor("knn", spec)
    with pytest.raises(ValueError, match="once"):
        make_predictor(f"knn:{data_dir}", spec, experience=str(data_dir))
    with pytest.raises(ValueError, match="takes k and target"):
        make_predictor("knn", spec, experience=str(data_dir), mode="x")
    with pytest.raises(ValueError, match="No dataset"):
        make_predictor("knn:/nonexistent/bank", spec)
    with pytest.raises(ValueError, match="'cartpole_pymunk'.*'cartpole'"):
        make_predictor(f"knn:{data_dir}", SPEC)  # Gymnasium's cart pole: another world's spec


def test_knn_in_gym_make_and_make_vec_env(data_dir):
    from fwm_gym.gym.vector import make_vec_env

    env = gym.make("FWM-CartPole-v0", predictor="knn", predictor_kwargs={"experience": str(data_dir)})
    frame, info = env.reset(seed=0)
    for _ in range(3):
        frame, _, terminated, truncated, info = env.step(1)
    assert frame.shape == env.observation_space.shape and not info["fallbacks"]
    env.close()
    venv = make_vec_env("FWM-CartPole-v0", n_envs=2, seed=0, predictor=f"knn:{data_dir}")
    venv.reset()
    obs, _, _, infos = venv.step(np.array([0, 1]))
    assert obs.shape[0] == 2 and all("latent" in i for i in infos)
    venv.close()
