# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's numbers; run from the repository root)
import sys, json, torch

torch.set_num_threads(1)
from fwm_gym.training.dream import dream, evaluate

real, imag, lr, tag = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
out = f"/tmp/dream/coll_{tag}"
r = dream("cartpole", real, 2, out, imagined_steps=imag, eval_episodes=3, members=1, agent_kwargs={"gamma": 0.995, "learning_rate": lr})
m, s, _ = evaluate(out, 20, 20_000_002)
print(json.dumps({"tag": tag, "curve": [(x["real_transitions"], x["real_return_mean"]) for x in r.rows], "fresh20": [m, s]}), flush=True)
