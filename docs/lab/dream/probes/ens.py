# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's numbers; run from the repository root)
import sys, json, torch

torch.set_num_threads(1)
from fwm_gym.training.dream import dream, evaluate

members, penalty, seed = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
out = f"/tmp/dream/ens_m{members}_p{penalty}_s{seed}"
r = dream("cartpole", 1000, seed, out, imagined_steps=8192, eval_episodes=3, members=members, penalty=penalty, agent_kwargs={"gamma": 0.995})
m, s, _ = evaluate(out, 20, 20_000_000 + seed)
print(
    json.dumps(
        {
            "members": members,
            "penalty": penalty,
            "seed": seed,
            "curve": [(x["real_transitions"], x["real_return_mean"]) for x in r.rows],
            "fresh20": [m, s],
            "s": r.rows[-1]["seconds"],
        }
    ),
    flush=True,
)
