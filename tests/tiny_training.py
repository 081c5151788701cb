"""The tiny training setup of the training tests, in the test process and through train.py.

configs/synthetic.py at its smallest: 256x256 pairs and crops, D = 16, batch 1, one learning
rate, a log line and a checkpoint every step, no evaluation. tests/test_train.py,
tests/test_train_faults.py and the train.py processes they start build the same train step from
it, so that the session's persistent compilation cache (tests/conftest.py) compiles it once for
all of them: the data, loop, checkpoint and evaluation fields leave the program alone, while
the batch size, the learning rate (a constant in the program) or a model field make another.
tests/test_multihost.py starts from it too, with a program of its own (batch 2, XLA's
convolutions, the stacked-ConvGRU aggregator).
"""

import os
import subprocess
import sys

from configs import synthetic

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIELDS = {"max_disp": 16, "data.synthetic_max_disp": 16, "data.synthetic_height": 256,
          # = synthetic.py's crop: no random crop, each sample is one fixed batch
          "data.synthetic_width": 256,
          "data.synthetic_length": 2, "batch_size": 1, "learning_rate": 2e-3,
          "log_every_steps": 1, "checkpoint_every_steps": 1, "num_eval_images": 0,
          "progress_bar": False}


def config(changes=None):
  """configs/synthetic.py with FIELDS, then `changes`.

  Args:
    changes: {dotted field name ("data.synthetic_length"): value}.

  Returns:
    the ConfigDict.
  """
  config_dict = synthetic.get_config()
  config_dict.update_from_flattened_dict({**FIELDS, **(changes or {})})
  return config_dict


def start_train_py(workdir, log, changes=None, flags=()):
  """Starts train.py as the README writes it, on FIELDS and `changes`, in the session's cache.

  Every program the process compiles goes into the cache (not only those over conftest's
  threshold), so that a restarted process compiles nothing.

  Args:
    workdir: its --workdir.
    log: file its log (stderr) is appended to.
    changes: {dotted field name: value} after FIELDS, each passed as --config.NAME=VALUE.
    flags: further command-line flags.

  Returns:
    the subprocess.Popen.
  """
  command = [sys.executable, "train.py", "--config=configs/synthetic.py", f"--workdir={workdir}",
             *(f"--config.{k}={v}" for k, v in {**FIELDS, **(changes or {})}.items()), *flags]
  env = dict(os.environ, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
  with open(log, "a") as stderr:
    return subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=stderr)


def tail(log):
  """The last 3000 characters of the file `log`."""
  with open(log) as f:
    return f.read()[-3000:]
