"""Same-run comparison with the authors' PyTorch release: time per pass and process peak RSS.

The release (github.com/hongzhidu/SRHNet) is not part of this project: point
--release_dir at a checkout of it (the directory holding models/SHRNet.py). Its model
runs on the CPU with random weights, its `.cuda()` calls made no-ops and its SPP's
`align_corners='False'` (a string, which current torch rejects) passed as the bool False,
under torch.set_num_threads(--threads). Ours runs the same pass: evaluation at max_disp 192, or
one training step (the 0.4 / 1.2 smooth-L1 loss of both heads and its gradient, no
optimiser update) with remat "step" (and the features rematerialised unless
--no-remat_features), its convolutions oneDNN's or XLA's (--conv_backend).

Each (mode, size) is measured --rounds times, alternating release and ours (which goes
first alternates too), each time in a fresh process pinned to --threads cores: --warmup
untimed passes, then --runs timed ones, and the process's peak RSS (imports, compilation and
the passes). Alternating in one run is what makes the two comparable on a machine whose
speed drifts with other tenants' work.

  PYTHONPATH=. python benchmarks/vs_release.py --release_dir ~/src/SRHNet \
      --modes eval,train --sizes 256x512,384x1248
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def release_worker(config):
  """Child: the release's SHRNet, one configuration; prints one JSON line."""
  import resource
  import torch
  import torch.nn.functional as F
  torch.set_num_threads(config["threads"])
  torch.Tensor.cuda = lambda self, *args, **kwargs: self  # the release allocates with .cuda()
  interpolate = F.interpolate

  def interpolate_bool(*args, align_corners=None, **kwargs):
    if isinstance(align_corners, str):
      align_corners = align_corners == "True"
    return interpolate(*args, align_corners=align_corners, **kwargs)

  F.interpolate = interpolate_bool
  sys.path.insert(0, config["release_dir"])
  from models.SHRNet import SHRNet  # pylint: disable=import-outside-toplevel

  torch.manual_seed(0)
  height, width = config["height"], config["width"]
  model = SHRNet(maxdisp=config["max_disp"])
  left, right = torch.randn(2, 1, 3, height, width)
  gt = torch.rand(1, height, width) * config["max_disp"]

  def run():
    if config["mode"] == "eval":
      model.eval()
      with torch.no_grad():
        model(left, right)
      return
    model.train()
    model.zero_grad()
    d1, d2 = model(left, right)
    mask = (gt > 0) & (gt < config["max_disp"])
    # srhnet.LOSS_WEIGHTS["srh"]; srh_jax is not imported here, since it would load JAX into
    # the release's process and its peak RSS.
    loss = (0.4 * F.smooth_l1_loss(d1[mask], gt[mask]) +
            1.2 * F.smooth_l1_loss(d2[mask], gt[mask]))
    loss.backward()

  _time_and_report(run, config, resource)


def ours_worker(config):
  """Child: srh-jax, one configuration; prints one JSON line."""
  import resource
  import jax
  from benchmarks import common
  from srh_jax.models import srhnet
  model = srhnet.SRHNet(max_disp=config["max_disp"], regression="streaming", remat="step",
                        remat_features=config["remat_features"] and config["mode"] == "train",
                        conv_backend=config["conv_backend"])
  variables = common.init_variables(model)
  fn, args = common.pass_args(model, config["mode"], 1, config["height"], config["width"],
                              variables)
  compiled = common.compile_pass(fn, args, config["mode"])
  _time_and_report(lambda: jax.block_until_ready(compiled(*args)), config, resource)


def _time_and_report(run, config, resource):
  """Times `run` and prints the JSON line; ru_maxrss is in KiB (Linux)."""
  for _ in range(config["warmup"]):
    run()
  walls = []
  for _ in range(config["runs"]):
    start = time.perf_counter()
    run()
    walls.append(time.perf_counter() - start)
  peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
  print(json.dumps({"wall_s": statistics.median(walls), "walls": walls,
                    "peak_rss_bytes": peak}), flush=True)


def measure(impl, config, timeout):
  """Runs one configuration in a fresh process; the parsed JSON line, or an error."""
  cmd = ["taskset", "-c", f"0-{config['threads'] - 1}", sys.executable, os.path.abspath(__file__),
         "--worker", impl, "--config", json.dumps(config)]
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(
      [os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
       os.environ.get("PYTHONPATH", "")]))
  try:
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
  except subprocess.TimeoutExpired:
    return {"error": f"over {timeout} s"}
  lines = [l for l in proc.stdout.splitlines() if l.startswith("{")]
  if proc.returncode or not lines:
    last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return {"error": f"exit {proc.returncode}: {last}"}
  return json.loads(lines[-1])


def summary(rows):
  """Per (mode, size): the fastest and the median of every timed run of every round, and
  the largest peak RSS. Other work on the machine only ever adds time, so the fastest
  runs are the least disturbed."""
  lines = ["| mode | size | runs | release fastest s | ours fastest s | speed-up (fastest) | "
           "release median s | ours median s | speed-up (median) | release process peak RSS "
           "GiB | ours process peak RSS GiB |", "|" + "---|" * 11]
  groups, failed = {}, 0
  for r in rows:
    if "error" not in r["release"] and "error" not in r["ours"]:
      groups.setdefault((r["mode"], r["size"]), []).append(r)
    else:
      failed += 1
  for (mode, size), group in groups.items():
    walls = {k: [w for r in group for w in r[k]["walls"]] for k in ("release", "ours")}
    peak = {k: max(r[k]["peak_rss_bytes"] for r in group) / 2.0 ** 30 for k in walls}
    fast = {k: min(v) for k, v in walls.items()}
    med = {k: statistics.median(v) for k, v in walls.items()}
    lines.append(f"| {mode} | {size} | {len(walls['ours'])} | {fast['release']:.2f} | "
                 f"{fast['ours']:.2f} | {fast['release'] / fast['ours']:.2f}x | "
                 f"{med['release']:.2f} | {med['ours']:.2f} | {med['release'] / med['ours']:.2f}x | "
                 f"{peak['release']:.2f} | {peak['ours']:.2f} |")
  if failed:
    lines += ["", f"{failed} round(s) with an error are left out (see the rounds below)."]
  return lines


def markdown(result):
  trains = any(r["mode"] == "train" for r in result["rows"])
  training_remat = ", training remat_features" if trains and result["remat_features"] else ""
  setup = "".join(f", {k} {result[k]}" for k in ("rounds", "runs", "warmup") if k in result)
  lines = [f"{result['date']}, {result['machine']['cpu']}, {result['machine']['cores']} cores, "
           f"threads {result['threads']}, max_disp {result['max_disp']}{setup}, ours with "
           f"{result['conv_backend']} convolutions"
           f"{training_remat}", ""]
  lines += summary(result["rows"]) + ["", "Each round (median of its runs):", ""]
  lines += ["| mode | size | round | release s | ours s | speed-up | release peak RSS GiB | "
            "ours peak RSS GiB | ours / release RSS | load (1 min) |", "|" + "---|" * 10]
  gib = 2.0 ** 30
  for r in result["rows"]:
    rel, our = r["release"], r["ours"]
    if "error" in rel or "error" in our:
      lines.append(f"| {r['mode']} | {r['size']} | {r['round']} | "
                   f"{rel.get('error', round(rel.get('wall_s', 0), 3))} | "
                   f"{our.get('error', round(our.get('wall_s', 0), 3))} | | | | | |")
      continue
    lines.append(
        f"| {r['mode']} | {r['size']} | {r['round']} | {rel['wall_s']:.3f} | "
        f"{our['wall_s']:.3f} | {rel['wall_s'] / our['wall_s']:.2f}x | "
        f"{rel['peak_rss_bytes'] / gib:.2f} | {our['peak_rss_bytes'] / gib:.2f} | "
        f"{our['peak_rss_bytes'] / rel['peak_rss_bytes']:.2f} | {r['load']:.1f} |")
  return "\n".join(lines) + "\n"


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--release_dir", help="checkout of hongzhidu/SRHNet")
  parser.add_argument("--modes", default="eval,train")
  parser.add_argument("--sizes", default="256x512,384x1248")
  parser.add_argument("--train_sizes", default="256x512")
  parser.add_argument("--max_disp", type=int, default=192)
  parser.add_argument("--threads", type=int, default=2)
  parser.add_argument("--conv_backend", default="onednn", choices=("xla", "onednn"),
                      help="where our 2-D convolutions run (srh_jax.ops.conv.conv_backend)")
  parser.add_argument("--remat_features", action=argparse.BooleanOptionalAction, default=True,
                      help="our training step also rematerialises the features (the training "
                      "config's default)")
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--runs", type=int, default=3)
  parser.add_argument("--warmup", type=int, default=1)
  parser.add_argument("--timeout", type=int, default=1800)
  parser.add_argument("--results", default="benchmarks/results/vs_release.json")
  parser.add_argument("--table", default="benchmarks/results/vs_release.md")
  parser.add_argument("--report_only", action="store_true", help="re-render --results")
  parser.add_argument("--worker", help=argparse.SUPPRESS)
  parser.add_argument("--config", help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.worker:
    {"release": release_worker, "ours": ours_worker}[args.worker](json.loads(args.config))
    return
  if args.report_only:
    with open(args.results) as f:
      result = json.load(f)
    with open(args.table, "w") as f:
      f.write(markdown(result))
    print(markdown(result))
    return
  if not args.release_dir or not os.path.isfile(
      os.path.join(args.release_dir, "models", "SHRNet.py")):
    parser.error(f"--release_dir {args.release_dir!r} must hold the release's models/SHRNet.py")
  from benchmarks import common
  result = {"machine": common.machine(), "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                               time.gmtime()),
            "threads": args.threads, "max_disp": args.max_disp, "rounds": args.rounds,
            "conv_backend": args.conv_backend, "remat_features": args.remat_features,
            "runs": args.runs, "warmup": args.warmup, "rows": []}
  for mode in args.modes.split(","):
    if mode not in ("eval", "train"):
      parser.error(f"--modes takes eval and train, got {mode!r}")
  for mode in args.modes.split(","):
    for size in (args.sizes if mode == "eval" else args.train_sizes).split(","):
      height, width = common.parse_size(size)
      config = {"mode": mode, "height": height, "width": width, "max_disp": args.max_disp,
                "threads": args.threads, "runs": args.runs, "warmup": args.warmup,
                "conv_backend": args.conv_backend, "remat_features": args.remat_features,
                "release_dir": os.path.abspath(args.release_dir)}
      for round_ in range(1, args.rounds + 1):
        row = {"mode": mode, "size": size, "round": round_,
               "load": common.load_average()[0]}
        for impl in ("release", "ours")[::1 if round_ % 2 else -1]:
          row[impl] = measure(impl, config, args.timeout)
        result["rows"].append(row)
        print(markdown(dict(result, rows=[row])).splitlines()[-1], flush=True)
        os.makedirs(os.path.dirname(args.results) or ".", exist_ok=True)
        with open(args.results, "w") as f:
          json.dump(result, f, indent=1)
        with open(args.table, "w") as f:
          f.write(markdown(result))
  print(markdown(result))


if __name__ == "__main__":
  main()
