"""How SilentCrossingCheck's defaults were chosen: alarms of the rule "all zero for d decisions while >= c vehicles
crossed the stop bars" per (d, c), on one clean hour of a city (Advanced-MaxPressure, seed 0), every approach counted.

The defaults (6 decisions, 8 vehicles; mdrc_rl.transforms.conservation) were read off jinan_2 and cologne8 only:
    python scripts/silent_crossing_tuning.py jinan_2 clean
    python scripts/silent_crossing_tuning.py cologne8 clean
``fail`` instead of ``clean`` fails the W and E sensors (what the rule should catch). Prints one JSON line.
"""
import json
import sys

import torch
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.transforms import SensorFailureAttack

city, fail = sys.argv[1], sys.argv[2] == "fail"
env = TrafficSignalEnv(city, features=("pressure", "running"), road_flows=True, seed=0)
policy = make_controller("advanced_max_pressure", env)
tenv = TransformedEnv(env, SensorFailureAttack(("W", "E"))) if fail else env
with torch.no_grad():
    td = tenv.rollout(10_000, policy, break_when_any_done=True)
states = [td[0].exclude(keys.NEXT), *td[keys.NEXT].unbind(0)]
n = states[0][keys.OBSERVATION].shape[0]
zero, crossed = [], []
for s in states:
    obs, valid = s[keys.OBSERVATION], s[keys.VALID].bool()
    z = ((obs == 0).all(-1) | ~valid).reshape(n, 4, 3).all(-1) & valid.reshape(n, 4, 3).any(-1)
    r = s[keys.ROADS]
    down = r["downstream"]
    feeds = down >= 0
    c = torch.zeros(n * 4).index_add_(0, (down * 4 + r["approach"])[feeds], (r["left"] + r["arrived"])[feeds].float())
    up = torch.zeros(n * 4).index_add_(0, (down * 4 + r["approach"])[feeds], (r["upstream"] < 0)[feeds].float()).reshape(n, 4) > 0
    zero.append(z)
    crossed.append(c.reshape(n, 4))
zero, crossed = torch.stack(zero), torch.stack(crossed)
T = zero.shape[0]
out = {"decisions": T, "approaches": int(zero.shape[1] * 4), "border": int(up.sum())}
for d in (1, 2, 3, 4, 6):
    for c in (1, 3, 5, 8):
        fires = 0
        for t in range(d - 1, T):
            win = zero[t - d + 1 : t + 1].all(0) & (crossed[t - d + 1 : t + 1].sum(0) >= c)
            fires += int(win.sum())
        out[f"d{d}c{c}"] = fires
print(city, "fail" if fail else "clean", json.dumps(out))
