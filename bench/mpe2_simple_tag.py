"""Reference for `usg bench sim`: PettingZoo MPE2 simple_tag, 6 adversaries chasing 2 good
agents, random continuous actions, one process (one core). Prints one JSON line."""
import json
import sys
import time

import numpy as np
from mpe2 import simple_tag_v3

seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
env = simple_tag_v3.parallel_env(
    num_good=2, num_adversaries=6, num_obstacles=2, max_cycles=1800, continuous_actions=True
)
env.reset(seed=0)
rng = np.random.default_rng(0)
shapes = {a: env.action_space(a).shape for a in env.possible_agents}
agents = len(env.possible_agents)

def run(limit_s):
    steps = 0
    t0 = time.perf_counter()
    while True:
        actions = {a: rng.random(shapes[a], dtype=np.float32) for a in env.agents}
        env.step(actions)
        steps += 1
        if not env.agents:
            env.reset()
        if steps % 100 == 0 and time.perf_counter() - t0 >= limit_s:
            return steps, time.perf_counter() - t0

run(min(1.0, seconds / 5))  # warm-up
steps, dt = run(seconds)
print(json.dumps({
    "reference": "mpe2 simple_tag_v3 (6 adversaries, 2 good, 2 obstacles, continuous random actions)",
    "agents": agents,
    "env_steps_per_s": steps / dt,
    "agent_steps_per_s": steps * agents / dt,
}))
