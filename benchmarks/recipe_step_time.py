"""Times the training step of configs/pretrain.py in variants, to choose the recipe's settings.

  PYTHONPATH=. python benchmarks/recipe_step_time.py float32:step:0 bfloat16:step:0 \
      float32:step:0:256:384:96

Each variant is dtype:remat:remat_features[:crop_h:crop_w:max_disp]; one process, variants in
turn, random weights and a random batch; prints the compile time and three step times (the
step as train.py compiles and runs it, through train_step.make_programs).
"""

import sys
import time

import jax
import numpy as np

from configs import pretrain
from srh_jax.train import host_memory
from srh_jax.train import sharding
from srh_jax.train import step as train_step


def main(specs):
  mesh = sharding.make_mesh()
  for spec in specs:
    parts = spec.split(":")
    config = pretrain.get_config()
    config.model.dtype, config.model.remat = parts[0], parts[1]
    config.model.remat_features = parts[2] == "1"
    if len(parts) > 3:
      config.crop_size = (int(parts[3]), int(parts[4]))
      config.max_disp = int(parts[5])
    programs = train_step.make_programs(config, pretrain.PAIRS, mesh)
    state = programs.init(jax.random.key(0, impl="rbg"))
    h, w = config.crop_size
    rng = np.random.default_rng(0)
    batch = sharding.shard_batch({
        "left": rng.normal(size=(1, h, w, 3)).astype(np.float32),
        "right": rng.normal(size=(1, h, w, 3)).astype(np.float32),
        "disparity": rng.uniform(1, config.max_disp - 1, (1, h, w)).astype(np.float32),
        "valid": np.ones((1, h, w), bool)}, mesh)
    start = time.time()
    step = host_memory.compile_and_release_heap(programs.train_step, state, batch)
    compile_seconds = time.time() - start
    times = []
    for _ in range(3):
      start = time.time()
      state, metrics = step(state, batch)
      jax.block_until_ready(metrics)
      times.append(time.time() - start)
    print(f"{spec}: compile {compile_seconds:.0f} s, steps " +
          " ".join(f"{t:.2f}" for t in times) + " s", flush=True)


if __name__ == "__main__":
  main(sys.argv[1:])
