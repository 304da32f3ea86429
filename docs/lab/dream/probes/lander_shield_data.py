# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""The shield's MLP trained on held actions too: does it then see where a held action goes?

benchmarks/bench_shield.py trains the lander's MLP on 40 x 100 real steps of the noisy
controller (noise 0.7), whose actions switch every few steps, and their mirror images; the
shield then asks it about actions held for k steps. Here half of the sequences are the bench's
and half are sticky random actions (each step keeps the last action with probability REPEAT:
holds of 1 / (1 - REPEAT) steps on average), the same number of real steps in all, mirrored, the
bench's training (150 epochs, seed 0). The file is saved to OUT; then the shield runs the bench's
tuning episodes with it (benchmarks/bench_shield.py's run_row, each candidate held for k steps).

    python docs/lab/dream/probes/lander_shield_data.py OUT REPEAT EPISODES FIRST K[,K...] [SEQUENCES [ROLLOUT [ROLLOUT_EPOCHS [M]]]]

SEQUENCES (default 40, the bench's) real sequences of 100 steps in all, half of each kind.
ROLLOUT > 0 (default 0) adds train_baseline's open-loop phase: ROLLOUT_EPOCHS (default 30) more
epochs on ROLLOUT-step rollouts of the model's own predictions. The segmented centroids of the
real sequences are kept beside OUT (lander_data_REPEAT_SEQUENCES.npz) for the next model.
M (default: the spec's history, 4) is the model's window of frames, and the shield's.
"""

import json
import os
import sys
import time
import types

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, "benchmarks")
import numpy as np
import torch

import fwm_gym  # noqa: F401
from bench_shield import MIRROR, record_sequence, run_row
from fwm_gym.experiments.data import make_real_world
from fwm_gym.pipeline.perception import gather
from fwm_gym.predict.learned import dataset_latents, load_baseline, save_baseline, train_baseline
from fwm_gym.world.worlds import get_world

out, repeat, episodes, first, ks = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), [int(k) for k in sys.argv[5].split(",")]
w = get_world("lunar_lander")
SEQUENCES, LENGTH = (int(sys.argv[6]) if len(sys.argv) > 6 else 40), 100
ROLLOUT = int(sys.argv[7]) if len(sys.argv) > 7 else 0
ROLLOUT_EPOCHS = int(sys.argv[8]) if len(sys.argv) > 8 else 30
M = int(sys.argv[9]) if len(sys.argv) > 9 else w.world_spec.history
cache = os.path.join(os.path.dirname(os.path.abspath(out)), f"lander_data_{repeat}_{SEQUENCES}.npz")


def sticky(seed):
    rng = np.random.default_rng(seed)
    last = [int(rng.integers(4))]

    def policy(frame):
        if rng.random() >= repeat:
            last[0] = int(rng.integers(4))
        return last[0]

    return policy


tic = time.perf_counter()
if not os.path.isfile(out) and os.path.isfile(cache):
    got = np.load(cache)
    torch.manual_seed(0)  # as below, after the collection
    data = types.SimpleNamespace(config={"world": w.name}, latents=got["latents"], actions=got["actions"])
    kw = {"rollout": ROLLOUT, "rollout_epochs": ROLLOUT_EPOCHS}
    save_baseline(train_baseline("mlp", data, w.world_spec, m=M, epochs=150, seed=0, progress=False, **kw), out)
elif not os.path.isfile(out):
    torch.manual_seed(0)
    rows = [record_sequence(w, i, 0, LENGTH, 0.7) for i in range(SEQUENCES // 2)]
    frames, actions = [r["frames"] for r in rows], [r["actions"] for r in rows]
    env = make_real_world(w)
    for i in range(SEQUENCES // 2):
        policy = sticky([1, i])
        got = gather(env, LENGTH, policy, seed=900_000 + i, max_tries=50)  # seeds of no benchmark
        frames.append(np.stack(got.frames))
        actions.append(np.asarray([*got.actions, policy(got.frames[-1])]))
    frames, actions = np.stack(frames), np.stack(actions)
    swap = np.asarray(MIRROR[w.name])
    frames, actions = np.concatenate([frames, frames[:, :, :, ::-1]]), np.concatenate([actions, swap[actions]])
    data = types.SimpleNamespace(config={"world": w.name}, frames=frames, actions=actions)
    np.savez(cache, latents=dataset_latents(data, w.world_spec), actions=actions)
    kw = {"rollout": ROLLOUT, "rollout_epochs": ROLLOUT_EPOCHS}
    predictor = train_baseline("mlp", data, w.world_spec, m=M, epochs=150, seed=0, progress=False, **kw)
    save_baseline(predictor, out)
print(json.dumps({"trained_s": round(time.perf_counter() - tic), "file": out}), flush=True)
predictor = load_baseline(out, world=w.name)
for k in ks:
    row = run_row(w, predictor, episodes, 400, 0.3, first, {"k": k, "threshold": 0.5, "continuations": 0, "m": M})
    print(
        json.dumps({"k": k, **{key: row[key] for key in ("unsafe", "episodes", "interventions_per_episode", "return_mean") if key in row}}),
        flush=True,
    )
