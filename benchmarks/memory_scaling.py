"""Memory of evaluation and training against image size and max_disp, per aggregator.

For every configuration (aggregation x mode x regression x max_disp x image size) a
fresh process, run under /usr/bin/time -v, compiles the pass, reports XLA's
compile-time memory analysis (temp, arguments, outputs) and, unless --no-rss, runs
one pass; its peak resident set size is the figure compared with the release. A training
step is compiled as train.py compiles it on CPU (`common.compile_pass`).
Configurations whose XLA estimate exceeds --limit_gib (or the memory available now)
are recorded as not fitting and never run; a process over --timeout is killed.

Results accumulate in a JSON file (a rerun replaces the records it measures again),
which is rendered as a Markdown table and two plots (memory against image size at
--plot_max_disp, and against max_disp at --plot_size).

  PYTHONPATH=. python benchmarks/memory_scaling.py --aggregations srh,cnn3d \
      --modes eval --sizes 256x512,384x1248 --max_disps 96,192
  PYTHONPATH=. python benchmarks/memory_scaling.py --report_only

--distribution_loss W measures training steps with the distribution loss at weight W
(config.distribution_loss_weight; "+ KL" in the table), which holds the full-resolution volume.
"""

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time

SIZES = "256x512,384x1248,544x960,1024x2048"
KEY_FIELDS = ("aggregation", "mode", "regression", "remat", "remat_features", "conv_backend",
              "max_disp", "size", "dtype", "batch", "xla_flags", "distribution_loss")


def worker(config, limit_gib, run_pass):
  """Runs in the child process (XLA_FLAGS set by the parent): compile, analyse, maybe run
  one pass; prints JSON lines."""
  import jax
  from benchmarks import common
  from srh_jax.models import srhnet

  model = srhnet.SRHNet(max_disp=config["max_disp"], aggregation=config["aggregation"],
                        regression=config["regression"], remat=config["remat"],
                        dtype=config["dtype"], remat_features=config["remat_features"],
                        conv_backend=config["conv_backend"])
  height, width = common.parse_size(config["size"])
  variables = common.init_variables(model)
  fn, args = common.pass_args(model, config["mode"], config["batch"], height, width, variables,
                              config.get("distribution_loss", 0.0))
  start = time.perf_counter()
  compiled = common.compile_pass(fn, args, config["mode"])
  report = {"xla": common.memory_analysis(compiled),
            "compile_s": round(time.perf_counter() - start, 1),
            "rss_after_compile": common.peak_rss_bytes()}
  estimate = report["xla"]["total"]
  available = common.available_bytes()
  if estimate > limit_gib * common.GIB:
    report["status"] = f"does not fit (XLA estimate {estimate / common.GIB:.1f} GiB)"
  elif estimate > available - common.GIB:
    report["status"] = (f"does not fit now (XLA estimate {estimate / common.GIB:.1f} GiB, "
                        f"{available / common.GIB:.1f} GiB available)")
  elif run_pass:
    print(json.dumps(report), flush=True)
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    report["pass_s"] = round(time.perf_counter() - start, 2)
    report["status"] = "ok"
  else:
    report["status"] = "compiled"
  print(json.dumps(report), flush=True)


def measure(config, args):
  """Runs `worker` for one configuration in a fresh process; returns its record."""
  cmd = ["/usr/bin/time", "-v", sys.executable, os.path.abspath(__file__), "--worker",
         json.dumps(config), "--limit_gib", str(args.limit_gib)] + ([] if args.rss else
                                                                     ["--no-rss"])
  env = dict(os.environ, XLA_FLAGS=config["xla_flags"], PYTHONPATH=os.pathsep.join(
      [os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
       os.environ.get("PYTHONPATH", "")]))
  record = dict(config, load_before=_load())
  proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=env, start_new_session=True)
  try:
    out, err = proc.communicate(timeout=args.timeout)
    timed_out = False
  except subprocess.TimeoutExpired:
    os.killpg(proc.pid, signal.SIGKILL)
    out, err = proc.communicate()
    timed_out = True
  lines = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
  if lines:
    record.update(lines[-1])
  rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", err)
  if timed_out:
    record["status"] = f"timeout (> {args.timeout} s)"
  elif proc.returncode:
    tail = [line for line in err.splitlines() if line.strip() and "\t" not in line][-3:]
    killed = "signal 9" in err or proc.returncode in (137, -9)
    record["status"] = ("out of memory (killed)" if killed else
                        f"failed (exit {proc.returncode}): {' | '.join(tail)[-300:]}")
  elif rss and record.get("status") == "ok":
    record["peak_rss"] = int(rss.group(1)) * 1024
  record["load_after"] = _load()
  return record


def _load():
  with open("/proc/loadavg") as f:
    return [float(v) for v in f.read().split()[:3]]


def _load_records(path):
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    return {_key(r): r for r in json.load(f)["records"]}


def _save(path, record, machine):
  """Adds `record` to the results file, re-read first so that concurrent runs add up."""
  records = _load_records(path)
  records[_key(record)] = record
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  with open(path + ".tmp", "w") as f:
    json.dump({"machine": machine, "records": list(records.values())}, f, indent=1)
  os.replace(path + ".tmp", path)
  return records


def _key(record):
  return tuple(record.get(k) for k in KEY_FIELDS)


def _remat(record):
  return record["remat"] + (" + features" if record["remat_features"] else "")


def _regression(record):
  """The regression, and "+ KL" where the training loss has the distribution term."""
  return record["regression"] + (" + KL" if record.get("distribution_loss") else "")


def _variant(record):
  """`_regression`, and the convolutions where they are oneDNN's."""
  return _regression(record) + (" / onednn" if record["conv_backend"] == "onednn" else "")


def _gib(value):
  return "" if value is None else f"{value / 2 ** 30:.2f}"


def markdown(records):
  lines = ["| aggregation | mode | regression | remat | convolutions | max_disp | size | "
           "XLA temp GiB | XLA args GiB | XLA out GiB | XLA total GiB | peak RSS GiB | pass s | "
           "status | load |",
           "|" + "---|" * 15]
  order = lambda r: (r["aggregation"], r["mode"], r["regression"], _remat(r), r["conv_backend"],
                     [int(v) for v in r["size"].split("x")], r["max_disp"])
  for r in sorted(records, key=order):
    xla = r.get("xla", {})
    lines.append(
        f"| {r['aggregation']} | {r['mode']} | {_regression(r)} | "
        f"{_remat(r) if r['mode'] == 'train' else '-'} | {r['conv_backend']} | "
        f"{r['max_disp']} | {r['size']} | "
        f"{_gib(xla.get('temp'))} | {_gib(xla.get('arguments'))} | {_gib(xla.get('outputs'))} | "
        f"{_gib(xla.get('total'))} | {_gib(r.get('peak_rss'))} | {r.get('pass_s', '')} | "
        f"{r.get('status', '')} | {r['load_before'][0]:.1f} |")
  return "\n".join(lines) + "\n"


# The authors' PyTorch release on a 2-core machine of this kind (random weights, float32):
# peak RSS in GB of evaluation (max_disp 192) by image size, and of a training step at
# 256x512. Reference figures, not measured here (benchmarks/vs_release.py measures both sides).
RELEASE_EVAL_RSS_GB = {"256x512": 0.70, "384x1248": 1.85}
RELEASE_TRAIN_RSS_GB = {"256x512": 5.45}


def plot(records, path_size, path_disp, plot_max_disp, plot_size, plot_train_size):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  def curves(ax, mode, metric, select, xkey):
    groups = {}
    for r in records:
      value = r.get("xla", {}).get("total") if metric == "xla" else r.get("peak_rss")
      if r["mode"] != mode or value is None or not select(r):
        continue
      label = f"{r['aggregation']} / {_variant(r)}" + (
          f" / remat {_remat(r)}" if mode == "train" else "")
      groups.setdefault(label, []).append((xkey(r), value / 2 ** 30))
    for label, points in sorted(groups.items()):
      points.sort()
      ax.plot([p[0] for p in points], [p[1] for p in points], "o-", label=label)
    reference = RELEASE_EVAL_RSS_GB if mode == "eval" else RELEASE_TRAIN_RSS_GB
    if metric == "rss" and xkey is pixels and plot_max_disp == 192:
      points = sorted((pixels({"size": k}), v * 1e9 / 2 ** 30) for k, v in reference.items())
      ax.plot([p[0] for p in points], [p[1] for p in points], "k*--", markersize=10,
              label="PyTorch release (reference figures)")
      groups["release"] = points
    ax.set_title(f"{mode}: {'XLA temp + args + outputs' if metric == 'xla' else 'peak RSS'}")
    ax.set_ylabel("GiB")
    ax.grid(alpha=0.3)
    if groups:
      ax.legend(fontsize=7)

  pixels = lambda r: (lambda h, w: h * w / 1e6)(*(int(v) for v in r["size"].split("x")))
  fig, axes = plt.subplots(2, 2, figsize=(11, 8))
  for row, mode in enumerate(("eval", "train")):
    for col, metric in enumerate(("xla", "rss")):
      curves(axes[row, col], mode, metric, lambda r: r["max_disp"] == plot_max_disp, pixels)
      axes[row, col].set_xlabel(f"megapixels (max_disp {plot_max_disp})")
  fig.tight_layout()
  fig.savefig(path_size, dpi=90)
  plt.close(fig)
  _plot_max_disp(plt, records, path_disp, plot_size, plot_train_size)


# The max_disp figure's two claims: (title, mode, size, {label: record fields}); XLA's
# convolutions, XLA's buffer total. The release has no measurement over max_disp (only the
# reference RSS in the size figure), so it is not drawn here.
def _disp_panels(eval_size, train_size):
  return (
      (f"evaluation at {eval_size}: memory against the disparity range", "eval", eval_size,
       {"srh, volume regression (the release's form)": {"aggregation": "srh",
                                                         "regression": "volume"},
        "srh, streaming regression": {"aggregation": "srh", "regression": "streaming"},
        "stacked ConvGRU, streaming": {"aggregation": "stacked_gru", "regression": "streaming"},
        "3D CNN (PSMNet), streaming": {"aggregation": "cnn3d", "regression": "streaming"}}),
      (f"srh training step at {train_size}, per remat mode", "train", train_size,
       {**{f"remat {remat}, {reg}": {"aggregation": "srh", "regression": reg, "remat": remat,
                                     "remat_features": False, "distribution_loss": None}
           for remat in ("step", "nested") for reg in ("volume", "streaming")},
        "remat step, streaming + KL loss": {"aggregation": "srh", "regression": "streaming",
                                            "remat": "step", "remat_features": False,
                                            "distribution_loss": 1.0}}))


def _plot_max_disp(plt, records, path, eval_size, train_size):
  """One panel per claim, every series with its max_disp sweep (single points left out)."""
  import matplotlib.ticker
  panels = _disp_panels(eval_size, train_size)
  fig, axes = plt.subplots(1, len(panels), figsize=(12, 4.8))
  for ax, (title, mode, size, series) in zip(axes, panels):
    for label, fields in series.items():
      points = sorted((r["max_disp"], r["xla"]["total"] / 2 ** 30) for r in records
                      if r["mode"] == mode and r["size"] == size and r["conv_backend"] == "xla"
                      and r.get("xla", {}).get("total") is not None
                      and all(r.get(k) == v for k, v in fields.items()))
      if len(points) > 1:
        ax.plot([p[0] for p in points], [p[1] for p in points], "o-", label=label)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("max_disp")
    ax.set_ylabel("GiB (XLA temp + arguments + outputs)")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ticks = sorted({r["max_disp"] for r in records if r["mode"] == mode and r["size"] == size})
    ax.set_xticks(ticks, [str(t) for t in ticks])
    for axis in (ax.yaxis.set_major_formatter, ax.yaxis.set_minor_formatter):
      axis(matplotlib.ticker.FormatStrFormatter("%.2g"))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)




def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  from benchmarks import common
  from srh_jax.models import srhnet
  parser.add_argument("--aggregations", type=common.csv(str), default="srh,stacked_gru,cnn3d")
  parser.add_argument("--modes", type=common.csv(str), default="eval,train")
  parser.add_argument("--regressions", type=common.csv(str), default="volume,streaming")
  parser.add_argument("--max_disps", type=common.csv(int), default="96,192,384,768")
  parser.add_argument("--sizes", type=common.csv(str), default=SIZES)
  parser.add_argument("--remat", default="step", help="training rematerialisation")
  parser.add_argument("--remat_features", action="store_true",
                      help="training also rematerialises the feature extractor's blocks")
  parser.add_argument("--conv_backend", default="xla", choices=("xla", "onednn"),
                      help="where the 2-D convolutions run (srh_jax.ops.conv.conv_backend)")
  parser.add_argument("--dtype", default="float32", choices=srhnet.DTYPES)
  parser.add_argument("--batch", type=int, default=1)
  parser.add_argument("--distribution_loss", type=float, default=0.0,
                      help="training: the distribution loss's weight (0: none)")
  parser.add_argument("--xla_flags", default=os.environ.get("XLA_FLAGS", ""))
  parser.add_argument("--rss", action=argparse.BooleanOptionalAction, default=True,
                      help="run one pass per configuration and measure its peak RSS")
  parser.add_argument("--limit_gib", type=float, default=16.0,
                      help="never run a configuration whose XLA estimate exceeds this")
  parser.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration")
  parser.add_argument("--results", default="benchmarks/results/memory_scaling.json")
  parser.add_argument("--table", default="benchmarks/results/memory_scaling.md")
  parser.add_argument("--plot_size_path", default="docs/memory_vs_size.png")
  parser.add_argument("--plot_disp_path", default="docs/memory_vs_max_disp.png")
  parser.add_argument("--plot_max_disp", type=int, default=192)
  parser.add_argument("--plot_size", default="384x1248")
  parser.add_argument("--plot_train_size", default="256x512")
  parser.add_argument("--report_only", action="store_true",
                      help="only render the table and plots from the results file")
  parser.add_argument("--worker", help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.worker:
    worker(json.loads(args.worker), args.limit_gib, args.rss)
    return

  records = _load_records(args.results)
  if not args.report_only:
    for agg in args.aggregations:
      for mode in args.modes:
        for reg in args.regressions:
          for size in args.sizes:
            for max_disp in args.max_disps:
              config = {"aggregation": agg, "mode": mode, "regression": reg,
                        "remat": args.remat if mode == "train" else "none",
                        "remat_features": args.remat_features and mode == "train",
                        "conv_backend": args.conv_backend,
                        "max_disp": max_disp, "size": size, "dtype": args.dtype,
                        "batch": args.batch, "xla_flags": args.xla_flags}
              if mode == "train" and args.distribution_loss:
                config["distribution_loss"] = args.distribution_loss
              record = measure(config, args)
              record["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
              print(markdown([record]).splitlines()[-1], flush=True)
              records = _save(args.results, record, common.machine())
  table = markdown(list(records.values()))
  with open(args.table, "w") as f:
    f.write(table)
  print(table)
  plot(list(records.values()), args.plot_size_path, args.plot_disp_path, args.plot_max_disp,
       args.plot_size, args.plot_train_size)


if __name__ == "__main__":
  main()
