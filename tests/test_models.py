"""SRH-Net: the scanned sweep, rematerialisation modes, parameter counts, input checks."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from srh_jax.models import aggregation
from srh_jax.models import convgru
from srh_jax.models import cost
from srh_jax.models import features
from srh_jax.models import layers
from srh_jax.models import regression
from srh_jax.models import srhnet

SIZE = 256  # the smallest image the feature extractor accepts

pytestmark = pytest.mark.usefixtures("level_0_compiles")


def _count(tree):
  return sum(int(np.prod(a.shape)) for a in jax.tree.leaves(tree))


def _init_key(seed):
  """A key for initialisation: XLA:CPU compiles the model's initialisers several times faster
  from RngBitGenerator keys than from threefry ones (as srh_jax/train/loop.py does)."""
  return jax.random.key(seed, impl="rbg")


class _Sweep(nn.Module):
  """The recurrent sweep on its own, on small feature maps (the full model needs H >= 256)."""
  remat: str = "none"
  step: str = "srh"

  def setup(self):
    self.aggregator = {"srh": aggregation.SRHStep,
                       "stacked_gru": aggregation.StackedGRUStep}[self.step]()

  def __call__(self, f_left, f_right, num_steps, train, fold=None):
    return aggregation.recurrent_sweep(self, f_left, f_right, num_steps, remat=self.remat,
                                       train=train, fold=fold)


@pytest.fixture(scope="module")
def sweep_inputs():
  rng = np.random.default_rng(0)
  fl = jnp.asarray(rng.normal(size=(1, 8, 12, 32)), jnp.float32)
  fr = jnp.asarray(rng.normal(size=(1, 8, 12, 32)), jnp.float32)
  # A threefry key, not _init_key: on these parameters the sweep's weighted sums agree to 1e-5
  # between orderings, while on those of RngBitGenerator key 0 they cancel further and agree
  # to 5e-5 only (measured with the remat modes).
  params = jax.jit(_Sweep().init, static_argnums=(3, 4))(jax.random.key(0), fl, fr, 7,
                                                         True)["params"]
  return fl, fr, params


@pytest.mark.parametrize("step", ["srh", "stacked_gru"])
def test_scan_equals_unrolled_python_loop(step, sweep_inputs):
  fl, fr, _ = sweep_inputs
  num_steps = 7
  sweep = _Sweep(step=step)
  params = jax.jit(sweep.init, static_argnums=(3, 4))(_init_key(1), fl, fr, num_steps, True)
  params = params["params"]
  scanned = jax.jit(sweep.apply, static_argnums=(3, 4))({"params": params}, fl, fr, num_steps,
                                                        True)

  step_module = aggregation.SRHStep() if step == "srh" else aggregation.StackedGRUStep()
  apply_step = jax.jit(step_module.apply, static_argnums=3)  # one compilation for every step
  state = step_module.initial_state(fl)
  padded = cost.pad_right_features(fr, num_steps)
  outs = []
  for i in range(num_steps):
    state, out = apply_step({"params": params["aggregator"]}, state,
                            cost.cost_map(fl, padded, i), True)
    outs.append(out)
  unrolled = tuple(jnp.stack([o[k] for o in outs], axis=1) for k in range(len(outs[0])))
  assert len(scanned) == len(unrolled) == (2 if step == "srh" else 1)
  for a, b in zip(scanned, unrolled):
    assert a.shape == (1, num_steps, 8, 12)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def _release_step(p, state, cost_map):
  """The release's `gru_f` forward at one disparity, layer by layer from the parameters
  (independent of `SRHStep`'s stages): (new state, (head 1's, head 2's cost map))."""
  gru = lambda name, n, x, h: convgru.ConvGRU(n).apply({"params": p[name]}, x, h)
  down = lambda name, n, x: layers.BasicConv(n, 2).apply({"params": p[name]}, x)
  conv2x = lambda name, n, deconv, x, skip: layers.Conv2x(n, deconv).apply(
      {"params": p[name]}, x, skip)
  head = lambda name, x: aggregation.Head().apply({"params": p[name]}, x)
  h1a, h2a, h3a, h1b, h4a, h2b = state
  h1a = gru("gru1a", 32, cost_map, h1a)
  h2a = gru("gru2a", 32, h1a, h2a)
  h3a = gru("gru3a", 48, down("conv1a", 48, h2a), h3a)
  h4a = gru("gru4a", 64, down("conv2a", 64, h3a), h4a)
  rem0 = conv2x("deconv2", 48, True, h4a, h3a)
  rem1 = conv2x("deconv1", 32, True, rem0, h2a)
  h1b = gru("gru1b", 48, conv2x("conv1b", 48, False, rem1, rem0), h1b)
  h2b = gru("gru2b", 64, conv2x("conv2b", 64, False, h1b, h4a), h2b)
  g = conv2x("deconv3b", 32, True, conv2x("deconv4b", 48, True, h2b, h1b), rem1)
  return (h1a, h2a, h3a, h1b, h4a, h2b), (head("head1", rem1), head("head2", g))


WAVEFRONT_STEPS = 5


@pytest.fixture(scope="module")
def wavefront_case():
  """32x32 features, 5 disparities: parameters, features, loss weights and the reference:
  the release's step in an unrolled Python loop, both heads' stacks and the gradient of their
  weighted sum w.r.t. the parameters and both feature maps. The loop reads the cost maps as
  the sweep does, convolved by parts (`aggregation.cost_inputs`; plain cost maps are the
  by-parts test's), so that only the order of the stages differs."""
  rng = np.random.default_rng(4)
  fl, fr = (jnp.asarray(rng.normal(size=(1, 32, 32, 32)), jnp.float32) for _ in range(2))
  n = WAVEFRONT_STEPS
  params = jax.jit(_Sweep().init, static_argnums=(3, 4))(jax.random.key(1), fl, fr, n,
                                                         True)["params"]
  weights = jnp.asarray(rng.normal(size=(2, 1, n, 32, 32)), jnp.float32)

  def reference(p, fl, fr):
    inputs, at = aggregation.cost_inputs(aggregation.SRHStep(), p["aggregator"], fl,
                                         cost.pad_right_features(fr, n))
    state = aggregation.SRHStep.initial_state(fl)
    outs = []
    for i in range(n):
      state, out = _release_step(p["aggregator"], state, at(inputs, i))
      outs.append(out)
    stacks = tuple(jnp.stack([o[k] for o in outs], axis=1) for k in range(2))
    return sum(jnp.sum(s * w) for s, w in zip(stacks, weights)), stacks

  (value, stacks), grads = jax.jit(jax.value_and_grad(reference, argnums=(0, 1, 2),
                                                      has_aux=True))(params, fl, fr)
  return params, fl, fr, weights, value, stacks, grads


def _sweep_value_and_grads(remat, num_steps=WAVEFRONT_STEPS):
  """A freshly traced, jitted ((value, stacks), gradients) of the weighted sum of both heads'
  stacks of a `num_steps` sweep, in the parameters and both feature maps; the weights are an
  argument. The wavefront and remat tests below build the same "step" program from it, so
  that the session's persistent compilation cache (tests/conftest.py) compiles it once; a
  fresh trace, because the by-parts test swaps a function that the trace reads."""
  def loss(params, f_left, f_right, weights):
    stacks = _Sweep(remat=remat).apply({"params": params}, f_left, f_right, num_steps, True)
    return sum(jnp.sum(s * w) for s, w in zip(stacks, weights)), stacks
  return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))


def _assert_same_value_and_grads(got, want, stacks_atol=1e-5):
  """Both ((value, stacks), gradients) alike, to float32 rounding."""
  (value, stacks), grads = got
  (want_value, want_stacks), want_grads = want
  assert len(stacks) == 2
  for a, b in zip(stacks, want_stacks):
    assert a.shape == b.shape
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=stacks_atol)
  np.testing.assert_allclose(float(value), float(want_value), rtol=1e-5)
  assert jax.tree.structure(grads) == jax.tree.structure(want_grads)
  for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(want_grads)):
    # Float32 rounding differs between the orderings; scale the bound to the gradient.
    b = np.asarray(b)
    np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5 * np.abs(b).max())


def test_wavefront_sweep_is_the_release_step_in_a_loop(wavefront_case):
  # The sweep runs hourglass 2 of disparity i beside hourglass 1 of i + 1: both heads'
  # stacks, in disparity order, and the gradients must be those of the plain recurrence.
  # Under the recipe's remat "step"; the other modes equal it (the remat test below).
  params, fl, fr, weights, want_value, want_stacks, want_grads = wavefront_case
  got = _sweep_value_and_grads("step")(params, fl, fr, weights)
  assert all(s.shape == (1, WAVEFRONT_STEPS, 32, 32) for s in got[0][1])
  _assert_same_value_and_grads(got, ((want_value, want_stacks), want_grads))


def test_remat_modes_give_same_outputs_and_gradients(wavefront_case):
  # 5 steps: "nested" runs them as 3 chunks of 2, the last one padded.
  params, fl, fr, weights, _, _, _ = wavefront_case
  results = {}
  for remat in aggregation.REMAT_MODES:
    init = lambda key, r=remat: _Sweep(remat=r).init(key, fl, fr, WAVEFRONT_STEPS, True)
    assert jax.tree.structure(jax.eval_shape(init, _init_key(0))["params"]) == \
        jax.tree.structure(params)
    results[remat] = _sweep_value_and_grads(remat)(params, fl, fr, weights)
  for remat in ("step", "nested"):
    _assert_same_value_and_grads(results[remat], results["none"])


def test_cost_convolution_by_parts_keeps_outputs_and_gradients(sweep_inputs, monkeypatch):
  # The sweep convolves the cost maps by parts after initialisation; plain cost maps
  # (what initialisation runs) must give the same outputs and gradients (parameters and
  # both feature maps). On sweep_inputs, not the wavefront case: there a relative change of
  # 1e-6 in the left features moves the gradients by 0.5 % (measured), as the two orderings'
  # rounding does.
  fl, fr, params = sweep_inputs
  weights = jnp.asarray(np.random.default_rng(3).normal(size=(2, 1, 7, 8, 12)), jnp.float32)
  original = aggregation.cost_inputs
  calls = []

  def spy(step, p, fl, fr, plain):
    calls.append(p is not None and not plain)
    return original(step, None if plain else p, fl, fr)

  monkeypatch.setattr(aggregation, "cost_inputs", lambda *a: spy(*a, plain=False))
  by_parts = _sweep_value_and_grads("step", 7)(params, fl, fr, weights)
  monkeypatch.setattr(aggregation, "cost_inputs", lambda *a: spy(*a, plain=True))
  plain = _sweep_value_and_grads("step", 7)(params, fl, fr, weights)
  assert calls == [True, False]  # the sweep took the by-parts path, then the plain one
  # The stacks (up to 11 here) differ by up to 1.6e-5 between the orderings (measured).
  _assert_same_value_and_grads(by_parts, plain, stacks_atol=5e-5)


def test_wavefront_evaluation_folds_head_2_in_disparity_order(wavefront_case):
  # Evaluation folds each head-2 cost map into the soft-argmin as the sweep makes it (the
  # last one after the scan): the disparity of the reference's head-2 stack.
  params, fl, fr, _, _, want_stacks, _ = wavefront_case
  max_disp, size = 4 * (WAVEFRONT_STEPS - 1), 4 * 32
  fold = regression.StreamingFold(WAVEFRONT_STEPS, max_disp, size, size)
  got = jax.jit(lambda p, fl, fr: _Sweep().apply({"params": p}, fl, fr, WAVEFRONT_STEPS,
                                                 False, fold))(params, fl, fr)
  want = regression.volume(want_stacks[1], max_disp, size, size)
  assert got.shape == (1, size, size)
  np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-4)


@pytest.fixture(scope="module")
def srh_model():
  model = srhnet.SRHNet(max_disp=16)
  rng = np.random.default_rng(2)
  left = jnp.asarray(rng.normal(size=(1, SIZE, SIZE, 3)), jnp.float32)
  right = jnp.roll(left, -3, axis=2)
  variables = jax.jit(model.init)(_init_key(0), left, right)
  disp = jax.jit(model.apply)(variables, left, right)
  return model, variables, left, right, disp


def test_parameter_counts_match_the_release(srh_model):
  _, variables, _, _, _ = srh_model
  params = variables["params"]
  assert _count(params) == 4_641_938
  assert _count(params["feature"]) == 3_339_552
  agg = params["aggregator"]
  assert _count(agg) == 1_302_386
  expected = {"gru1a": 83_104, "gru2a": 55_456, "gru3a": 124_656, "gru1b": 124_656,
              "gru4a": 221_504, "gru2b": 221_504, "head1": 2_393, "head2": 2_393}
  assert {k: _count(agg[k]) for k in expected} == expected
  # BatchNorm buffers live in batch_stats, the aggregation has none (GroupNorm only).
  assert set(variables["batch_stats"]) == {"feature"}


def test_eval_and_train_outputs(srh_model):
  model, variables, left, right, disp = srh_model
  assert disp.shape == (1, SIZE, SIZE) and disp.dtype == jnp.float32
  assert float(disp.min()) >= 0 and float(disp.max()) <= 16
  (d1, d2), updates = jax.jit(
      lambda v, l, r: model.apply(v, l, r, train=True, mutable=["batch_stats"]))(
          variables, left, right)
  assert d1.shape == d2.shape == (1, SIZE, SIZE)
  assert jax.tree.structure(updates["batch_stats"]) == jax.tree.structure(
      variables["batch_stats"])
  old = variables["batch_stats"]["feature"]["firstconv_0"]["bn"]["mean"]
  new = updates["batch_stats"]["feature"]["firstconv_0"]["bn"]["mean"]
  assert not np.allclose(np.asarray(old), np.asarray(new))


@pytest.mark.parametrize("mode", ["volume", "streaming"])
def test_training_log_distributions_are_what_the_disparities_average(srh_model, mode):
  _, variables, left, right, _ = srh_model
  model = srhnet.SRHNet(max_disp=16, regression=mode)
  (disps, log_probs), _ = jax.jit(lambda v: model.apply(
      v, left, right, train=True, log_prob=True, mutable=["batch_stats"]))(variables)
  assert len(log_probs) == len(disps) == 2
  k = np.arange(17)[None, :, None, None]
  for d, lp in zip(disps, log_probs):
    p = np.exp(np.asarray(lp, np.float64))
    assert lp.shape == (1, 17, SIZE, SIZE)
    np.testing.assert_allclose(p.sum(1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.sum(p * k, 1), np.asarray(d), atol=1e-3)
  with pytest.raises(ValueError, match="log_prob=True is for training"):
    model.apply(variables, left, right, log_prob=True)


def test_window_regression_streams_the_sweep_s_cost_maps(srh_model, monkeypatch):
  _, variables, left, right, disp = srh_model
  windowed = srhnet.SRHNet(max_disp=16, regression="window")
  # A regression that returns its input makes the volume path return its last cost stack
  # (unjitted: a jit of an equal model's apply may reuse the fixture's trace). The sweep's
  # fold must give what `regression.window` gives on that stack (tests/test_regression.py
  # checks it against the window over the volume).
  with monkeypatch.context() as patch:
    patch.setattr(regression, "regress", lambda costs, *_: costs)
    costs = srhnet.SRHNet(max_disp=16).apply(variables, left, right)
  local = windowed.apply(variables, left, right)
  np.testing.assert_allclose(local, regression.window(costs, 16, SIZE, SIZE), atol=1e-4)
  assert np.abs(np.asarray(local) - np.asarray(disp)).max() > 0.1
  # A window that spans the range is the release's soft-argmin.
  monkeypatch.setattr(regression, "WINDOW_RADIUS", 16)
  np.testing.assert_allclose(windowed.apply(variables, left, right), disp, atol=1e-4)
  with pytest.raises(ValueError, match="regression='window' is for evaluation"):
    windowed.apply(variables, left, right, train=True, mutable=["batch_stats"])


def test_variables_serve_a_different_max_disp(srh_model):
  _, variables, left, right, disp16 = srh_model
  wide = srhnet.SRHNet(max_disp=32)
  assert jax.tree.structure(jax.eval_shape(wide.init, jax.random.key(0), left, right)) == \
      jax.tree.structure(variables)
  disp32 = jax.jit(wide.apply)(variables, left, right)
  assert disp32.shape == disp16.shape
  assert float(disp32.max()) <= 32 and np.all(np.isfinite(np.asarray(disp32)))
  # A wider sweep re-weights the same recurrence: the outputs differ, the weights serve both.
  assert not np.allclose(np.asarray(disp16), np.asarray(disp32))


def test_rematerialised_features_give_the_same_outputs_statistics_and_gradients(srh_model):
  _, variables, left, _, _ = srh_model
  feature_vars = {k: variables[k]["feature"] for k in ("params", "batch_stats")}

  def loss(params, remat):
    out, updates = features.FeatureExtractor(remat=remat).apply(
        {"params": params, "batch_stats": feature_vars["batch_stats"]}, left, "batch",
        mutable=["batch_stats"])
    return jnp.sum(out * jnp.cos(out)), (out, updates["batch_stats"])

  # One remat per first convolution and residual block (3 + 3 + 16 + 3 + 3), none without.
  remats = lambda fn, *args: str(jax.make_jaxpr(fn)(*args)).count("remat2[")
  assert remats(lambda p: loss(p, False)[0], feature_vars["params"]) == 0
  assert remats(lambda p: loss(p, True)[0], feature_vars["params"]) == 28
  # SRHNet passes the option on to both views' extractors.
  train_apply = lambda remat: lambda v: srhnet.SRHNet(max_disp=16, remat_features=remat).apply(
      v, left, left, train=True, mutable=["batch_stats"])
  assert remats(train_apply(True), variables) - remats(train_apply(False), variables) == 56

  results = {remat: jax.jit(jax.value_and_grad(lambda p, r=remat: loss(p, r), has_aux=True))(
      feature_vars["params"]) for remat in (False, True)}
  (value, (out, stats)), grads = results[False]
  (value_r, (out_r, stats_r)), grads_r = results[True]
  np.testing.assert_allclose(float(value_r), float(value), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(out_r), np.asarray(out), rtol=1e-5, atol=1e-5)
  for a, b in zip(jax.tree.leaves(stats_r), jax.tree.leaves(stats)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  assert jax.tree.structure(grads_r) == jax.tree.structure(grads)
  # 50 layers of float32 in another fusion order: agree to 1e-3 of each leaf's scale.
  for a, b in zip(jax.tree.leaves(grads_r), jax.tree.leaves(grads)):
    b = np.asarray(b)
    np.testing.assert_allclose(np.asarray(a), b, rtol=1e-3, atol=1e-3 * np.abs(b).max())


def test_streaming_model_equals_volume_model(srh_model):
  _, variables, left, right, vol = srh_model
  stream = jax.jit(srhnet.SRHNet(max_disp=16, regression="streaming").apply)(
      variables, left, right)
  assert float(jnp.max(jnp.abs(vol - stream))) < 1e-3


@pytest.mark.parametrize("kwargs,shape,match", [
    ({}, (1, 250, 256, 3), "multiples of 16"),
    ({}, (1, 240, 576, 3), "at least 256"),
    ({}, (1, 256, 256, 1), r"\(B, H, W, 3\)"),
    ({"max_disp": 30}, (1, 256, 256, 3), "multiple of 4"),
    ({"aggregation": "psm"}, (1, 256, 256, 3), "aggregation must be one of"),
    ({"remat": "full"}, (1, 256, 256, 3), "remat must be one of"),
    ({"dtype": "float16"}, (1, 256, 256, 3), "dtype must be one of"),
])
def test_bad_inputs_raise_value_errors(kwargs, shape, match):
  x = jnp.zeros(shape)
  with pytest.raises(ValueError, match=match):
    jax.eval_shape(srhnet.SRHNet(**kwargs).init, jax.random.key(0), x, x)


def test_a_dtype_name_builds_the_program_of_its_jnp_type():
  # Configs name dtypes as strings (config.model.dtype = "bfloat16").
  x = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.float32)
  texts = []
  for dtype in ("bfloat16", jnp.bfloat16):
    model = srhnet.SRHNet(max_disp=8, dtype=dtype, conv_backend="xla")
    variables = jax.eval_shape(model.init, jax.random.key(0), x, x)
    texts.append(jax.jit(model.apply).lower(variables, x, x).as_text())
  assert texts[0] == texts[1] and "bf16" in texts[0]


def test_left_right_shape_mismatch_is_an_error():
  with pytest.raises(ValueError, match="differ in shape"):
    jax.eval_shape(srhnet.SRHNet().init, jax.random.key(0), jnp.zeros((1, 256, 256, 3)),
                   jnp.zeros((1, 256, 272, 3)))


@pytest.mark.parametrize("name,heads", [("stacked_gru", 1), ("cnn3d", 3)])
def test_ablation_aggregators_run(name, heads):
  model = srhnet.SRHNet(max_disp=8, aggregation=name)
  x = jnp.asarray(np.random.default_rng(3).normal(size=(1, SIZE, SIZE, 3)), jnp.float32)
  shapes = jax.eval_shape(
      lambda: model.apply(model.init(jax.random.key(0), x, x), x, x, train=True,
                          mutable=["batch_stats"])[0])
  assert len(shapes) == heads and all(s.shape == (1, SIZE, SIZE) for s in shapes)


def test_per_image_statistics_are_training_statistics_of_each_image(srh_model):
  model, variables, left, right, running = srh_model
  # Statistics unlike the fresh running averages (mean 0, var 1), so the modes differ.
  other_left, other_right = 3.0 * right + 1.0, 3.0 * left + 1.0
  per_image = jax.jit(srhnet.SRHNet(max_disp=16, batch_norm="per_image").apply)(
      variables, jnp.concatenate([left, other_left]), jnp.concatenate([right, other_right]))
  # Training at batch 1 normalises each view by its own statistics: the same function,
  # through flax's BatchNorm (the heads' last output, updates dropped).
  train = jax.jit(lambda l, r: model.apply(variables, l, r, train=True,
                                           mutable=["batch_stats"])[0][-1])
  for i, (l, r) in enumerate(((left, right), (other_left, other_right))):
    np.testing.assert_allclose(per_image[i], train(l, r)[0], atol=1e-3)  # float32 sums
  assert np.max(np.abs(per_image[0] - running[0])) > 0.01
  with pytest.raises(ValueError, match=r"SRHNet.batch_norm must be one of .* got 'batch'"):
    srhnet.SRHNet(max_disp=16, batch_norm="batch").apply(variables, left, right)
