"""A training run's curves as an image: training EPE and each evaluated split's EPE and bad-2.

  PYTHONPATH=. python studies/plot_run.py --workdir=RUN_WORKDIR --out=docs/pretrain_curves.png \
      [--baseline=val_ood:benchmarks/results/sgbm_pretrain_val_ood.json ...] [--step_offset=N]

Reads the run's metrics.jsonl (training, logged every log_every_steps) and eval_metrics.jsonl
(one record per evaluation and split); a baseline's metrics.json (e.g. `evaluate.py
--baseline=sgbm` on the same pairs) is drawn as a dashed line of its split's colour.
--step_offset is added to every step: for a run initialised (config.init_checkpoint) from the
weights of another run's step N, its curves on that run's step axis.
"""

import argparse
import collections
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # pylint: disable=wrong-import-position

from srh_jax.train import run_log  # pylint: disable=wrong-import-position


def _records(path):
  return run_log.read(path) if os.path.exists(path) else []


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--workdir", required=True)
  parser.add_argument("--out", required=True, help="PNG to write")
  parser.add_argument("--baseline", action="append", default=[], metavar="SPLIT:METRICS_JSON")
  parser.add_argument("--step_offset", type=int, default=0,
                      help="added to every step (the step of the weights the run started from)")
  args = parser.parse_args(argv)
  step = lambda record: record["step"] + args.step_offset

  train = _records(os.path.join(args.workdir, "metrics.jsonl"))
  evals = collections.defaultdict(list)
  for record in _records(os.path.join(args.workdir, "eval_metrics.jsonl")):
    evals[record.get("split", "eval")].append(record)
  if not train:
    raise SystemExit(f"{args.workdir}/metrics.jsonl has no records")

  fig, (ax_epe, ax_bad) = plt.subplots(1, 2, figsize=(12, 4.2))
  ax_epe.plot([step(r) for r in train], [r["epe"] for r in train], color="0.6", lw=0.8,
              label="training batch (crop, per-image BN)")
  colors = {}
  for split, records in sorted(evals.items()):
    steps = [step(r) for r in records]
    line, = ax_epe.plot(steps, [r["epe"] for r in records], "o-", ms=3, label=split)
    colors[split] = line.get_color()
    ax_bad.plot(steps, [r["bad2"] for r in records], "o-", ms=3, color=colors[split], label=split)
  for spec in args.baseline:
    split, path = spec.split(":", 1)
    with open(path) as f:
      result = json.load(f)
    name = f"{result.get('method', 'baseline')} on {split}"
    for ax, key in ((ax_epe, "epe"), (ax_bad, "bad2")):
      ax.axhline(result[key], ls="--", lw=1, color=colors.get(split, "k"), label=name)
  ax_epe.set(xlabel="step", ylabel="EPE (px)", title="end-point error")
  ax_bad.set(xlabel="step", ylabel="bad-2 (%)", title="pixels off by more than 2 px")
  ax_bad.set_xlim(ax_epe.get_xlim())
  for ax in (ax_epe, ax_bad):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
  fig.suptitle(f"{os.path.basename(os.path.normpath(args.workdir))}: up to step {step(train[-1])}")
  fig.tight_layout()
  fig.savefig(args.out, dpi=110)
  print(f"wrote {args.out}")


if __name__ == "__main__":
  main()
