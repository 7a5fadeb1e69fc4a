"""Weight conversion: Keras ResNet50/101 (built here, randomised) and torchvision-layout state dicts."""

import os

os.environ["KERAS_BACKEND"] = "jax"  # before keras is imported anywhere in this process

import functools
import importlib.util
import pathlib
import subprocess
import sys

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data
import skimage.transform

from cforce.errors import CheckpointError
from cforce.models import convert, resnet

REPO = pathlib.Path(__file__).resolve().parents[1]
STAGES = ("stem", "pool", "stage2", "stage3", "stage4", "stage5")
TOL = 1e-4  # max-abs error relative to the activation's max |value|


def _images(h=80, w=96) -> np.ndarray:
  """(2, h, w, 3) float32 0..255: two scikit-image photographs, non-square so H/W mix-ups show."""
  imgs = [skimage.transform.resize(im, (h, w), preserve_range=True, anti_aliasing=True)
          for im in (skimage.data.astronaut(), skimage.data.chelsea())]
  return np.stack(imgs).astype(np.float32)


def _rel_err(got, ref) -> float:
  ref = np.asarray(ref)
  return float(np.abs(np.asarray(got) - ref).max() / np.abs(ref).max())


# ---------------------------------------------------------------------------------------------------
# Keras

def _randomise(model, rng):
  import keras
  for layer in model.layers:
    w = layer.get_weights()
    if isinstance(layer, keras.layers.BatchNormalization):
      c = w[0].shape
      layer.set_weights([rng.uniform(0.5, 1.5, c), rng.normal(0, 0.2, c), rng.normal(0, 0.2, c),
                         rng.uniform(0.5, 2.0, c)])
    elif isinstance(layer, keras.layers.Conv2D):
      layer.set_weights([w[0], rng.normal(0, 0.1, w[1].shape)])


def _add_colon_zero(src: pathlib.Path, dst: pathlib.Path):
  """Rewrites a by-name h5 file with Keras 2 weight names ('conv1_conv/kernel:0'), as downloaded."""
  with h5py.File(src, "r") as fin, h5py.File(dst, "w") as fout:
    for k, v in fin.attrs.items():
      fout.attrs[k] = v
    for name in fin.attrs["layer_names"]:
      name = name.decode() if isinstance(name, bytes) else name
      g = fout.create_group(name)
      names = []
      for wn in fin[name].attrs["weight_names"]:
        wn = wn.decode() if isinstance(wn, bytes) else wn
        names.append(f"{wn}:0".encode())
        g.create_dataset(f"{wn}:0", data=fin[name][wn][()])
      g.attrs["weight_names"] = names


@pytest.fixture(scope="module")
def keras_refs(tmp_path_factory):
  """Per depth: Keras stage outputs on the photographs and the weights in three file layouts."""
  import keras
  from keras.src.legacy.saving import legacy_h5_format
  assert keras.backend.backend() == "jax"
  tmp = tmp_path_factory.mktemp("keras")
  x = np.asarray(keras.applications.resnet.preprocess_input(_images()))
  rng = np.random.default_rng(0)
  refs = {}
  for depth, ctor in ((50, keras.applications.ResNet50), (101, keras.applications.ResNet101)):
    model = ctor(weights=None, include_top=False, input_shape=x.shape[1:])
    _randomise(model, rng)
    _, blocks = resnet.architecture(depth)
    names = ["conv1_relu", "pool1_pool"] + [f"conv{s + 2}_block{n}_out" for s, n in enumerate(blocks)]
    probe = keras.Model(model.input, [model.get_layer(n).output for n in names])
    outs = dict(zip(STAGES, (np.asarray(o) for o in probe(x, training=False))))
    outs["features"] = outs["stage5"].mean(axis=(1, 2))
    files = {"keras3": tmp / f"r{depth}.weights.h5", "legacy": tmp / f"r{depth}.h5",
             "legacy_colon0": tmp / f"r{depth}_colon0.h5"}
    model.save_weights(files["keras3"])
    with h5py.File(files["legacy"], "w") as f:
      legacy_h5_format.save_weights_to_hdf5_group(f, model)
    _add_colon_zero(files["legacy"], files["legacy_colon0"])
    refs[depth] = {"outs": outs, "files": files}
  return x, refs


@pytest.mark.parametrize("depth", [50, 101])
@pytest.mark.parametrize("layout", ["keras3", "legacy", "legacy_colon0"])
def test_keras_conversion_matches_every_stage(keras_refs, depth, layout):
  x, refs = keras_refs
  variables, report = convert.from_keras_h5(refs[depth]["files"][layout], depth, with_report=True)
  assert report.ok and not report.ignored
  assert len(report.converted) == {50: 318, 101: 624}[depth]
  got = resnet.ResNet(depth=depth, variant="keras").apply(variables, x, return_stages=True)
  errors = {k: _rel_err(got[k], ref) for k, ref in refs[depth]["outs"].items()}
  print(f"ResNet{depth} {layout} relative max-abs error:", {k: f"{e:.2e}" for k, e in errors.items()})
  assert got["features"].shape == (2, 2048)
  assert max(errors.values()) <= TOL, errors


def test_keras_wrong_depth_and_bad_files(keras_refs, tmp_path):
  _, refs = keras_refs
  for layout in ("keras3", "legacy"):
    with pytest.raises(CheckpointError, match="101"):
      convert.from_keras_h5(refs[50]["files"][layout], 101)
    with pytest.raises(CheckpointError, match="50"):
      convert.from_keras_h5(refs[101]["files"][layout], 50)
  _, report = convert.from_keras_h5(refs[50]["files"]["legacy"], 101, strict=False, with_report=True)
  assert "params/stage4_block23/conv1/kernel" in report.missing and not report.unexpected

  not_h5 = tmp_path / "notes.h5"
  not_h5.write_text("not hdf5")
  with pytest.raises(CheckpointError, match="notes.h5"):
    convert.from_keras_h5(not_h5, 50)

  # A classifier is ignored; a mis-shaped tensor is refused with its name.
  edited = tmp_path / "edited.h5"
  edited.write_bytes(refs[50]["files"]["legacy"].read_bytes())
  with h5py.File(edited, "r+") as f:
    names = [n.encode() if isinstance(n, str) else n for n in f.attrs["layer_names"]]
    f.attrs["layer_names"] = names + [b"predictions"]
    g = f.create_group("predictions")
    g.attrs["weight_names"] = [b"predictions/kernel", b"predictions/bias"]
    g.create_dataset("predictions/kernel", data=np.zeros((2048, 10), np.float32))
    g.create_dataset("predictions/bias", data=np.zeros((10,), np.float32))
  _, report = convert.from_keras_h5(edited, 50, with_report=True)
  assert report.ignored == ("predictions/kernel", "predictions/bias") and report.ok
  with h5py.File(edited, "r+") as f:
    del f["conv3_block2_2_bn/conv3_block2_2_bn/beta"]
    f["conv3_block2_2_bn/conv3_block2_2_bn/beta"] = np.zeros((7,), np.float32)
  with pytest.raises(CheckpointError, match=r"conv3_block2_2_bn/beta has shape \(7,\)"):
    convert.from_keras_h5(edited, 50)


def _load_cli():
  spec = importlib.util.spec_from_file_location("convert_resnet_cli", REPO / "tools" / "convert_resnet.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def test_cli_writes_checkpoint_that_loads(keras_refs, tmp_path, capsys):
  x, refs = keras_refs
  cli = _load_cli()
  out = tmp_path / "ckpt"
  assert cli.main(["--source", "keras", "--weights", str(refs[50]["files"]["keras3"]), "--out", str(out),
                   "--depth", "50"]) == 0
  assert "318 converted" in capsys.readouterr().out
  loaded = convert.load_converted(out, depth=50, variant="keras", in_channels=3)
  direct = convert.from_keras_h5(refs[50]["files"]["keras3"], 50)
  jax.tree.map(np.testing.assert_array_equal, loaded, direct)
  assert sorted(p.name for p in out.iterdir()) == ["meta.json", "variables.npz"]
  assert convert.read_meta(out)["report"]["unexpected"] == 0
  with pytest.raises(CheckpointError, match="depth=50"):
    convert.load_converted(out, depth=101)

  # Existing output folder, wrong depth, inflation to a flow stem.
  assert cli.main(["--source", "keras", "--weights", str(refs[50]["files"]["keras3"]), "--out", str(out),
                   "--depth", "50"]) == 2
  assert "already exists" in capsys.readouterr().err
  assert cli.main(["--source", "keras", "--weights", str(refs[50]["files"]["keras3"]),
                   "--out", str(tmp_path / "bad")]) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and "r50.weights.h5" in err and "ResNet-101" in err
  assert not (tmp_path / "bad").exists()
  flow = tmp_path / "flow"
  assert cli.main(["--source", "keras", "--weights", str(refs[50]["files"]["legacy"]), "--out", str(flow),
                   "--depth", "50", "--in_channels", "20"]) == 0
  assert convert.load_converted(flow)["params"]["conv1"]["kernel"].shape == (7, 7, 20, 64)


def test_cli_bad_file_exits_2_with_one_line(tmp_path):
  bad = tmp_path / "weights.safetensors"
  bad.write_bytes(b"\x00garbage")
  proc = subprocess.run([sys.executable, str(REPO / "tools" / "convert_resnet.py"), "--source", "torchvision",
                         "--weights", str(bad), "--out", str(tmp_path / "out")],
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2
  assert len(proc.stderr.strip().splitlines()) == 1 and "weights.safetensors" in proc.stderr
  assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------------------------
# torchvision layout, without torch: a synthetic state dict and a reference forward in torch's layout

_TV_ARCH = {18: ("basic", (2, 2, 2, 2)), 50: ("bottleneck", (3, 4, 6, 3)), 101: ("bottleneck", (3, 4, 23, 3))}


def _tv_state_dict(depth, rng, width=64, in_channels=3, classes=10) -> dict[str, np.ndarray]:
  """Random weights under torchvision's resnet key names and OIHW shapes."""
  kind, blocks = _TV_ARCH[depth]
  expansion = 1 if kind == "basic" else 4
  sd = {}

  def conv(name, o, i, k):
    sd[f"{name}.weight"] = rng.normal(0, np.sqrt(2 / (i * k * k)), (o, i, k, k)).astype(np.float32)

  def bn(name, c):
    sd[f"{name}.weight"] = rng.uniform(0.5, 1.5, c).astype(np.float32)
    sd[f"{name}.bias"] = rng.normal(0, 0.2, c).astype(np.float32)
    sd[f"{name}.running_mean"] = rng.normal(0, 0.2, c).astype(np.float32)
    sd[f"{name}.running_var"] = rng.uniform(0.5, 2.0, c).astype(np.float32)
    sd[f"{name}.num_batches_tracked"] = np.array(7, np.int64)

  conv("conv1", width, in_channels, 7)
  bn("bn1", width)
  inplanes = width
  for li, n in enumerate(blocks):
    planes, stride = width * 2**li, 1 if li == 0 else 2
    for b in range(n):
      p = f"layer{li + 1}.{b}"
      if kind == "basic":
        conv(f"{p}.conv1", planes, inplanes, 3), bn(f"{p}.bn1", planes)
        conv(f"{p}.conv2", planes, planes, 3), bn(f"{p}.bn2", planes)
      else:
        conv(f"{p}.conv1", planes, inplanes, 1), bn(f"{p}.bn1", planes)
        conv(f"{p}.conv2", planes, planes, 3), bn(f"{p}.bn2", planes)
        conv(f"{p}.conv3", planes * 4, planes, 1), bn(f"{p}.bn3", planes * 4)
      if b == 0 and (stride != 1 or inplanes != planes * expansion):
        conv(f"{p}.downsample.0", planes * expansion, inplanes, 1), bn(f"{p}.downsample.1", planes * expansion)
      inplanes = planes * expansion
  sd["fc.weight"] = rng.normal(0, 0.01, (classes, inplanes)).astype(np.float32)
  sd["fc.bias"] = np.zeros(classes, np.float32)
  return sd


def _tv_reference(sd, x_nhwc, depth) -> dict[str, np.ndarray]:
  """torchvision's forward (v1.5, eval mode) written in NCHW / OIHW with torch's (k//2, k//2) padding."""
  floats = {k: v for k, v in sd.items() if v.dtype == np.float32}
  out = jax.jit(functools.partial(_tv_forward, depth=depth))(floats, x_nhwc)
  out = {k: np.asarray(v) for k, v in out.items()}
  out["features"] = out["stage5"].mean(axis=(1, 2))
  return out


def _tv_forward(sd, x_nhwc, depth):
  kind, blocks = _TV_ARCH[depth]

  def conv(x, name, stride):
    w = jnp.asarray(sd[f"{name}.weight"])
    p = w.shape[-1] // 2
    return jax.lax.conv_general_dilated(x, w, (stride, stride), [(p, p), (p, p)],
                                        dimension_numbers=("NCHW", "OIHW", "NCHW"),
                                        precision=jax.lax.Precision.HIGHEST)

  def bn(x, name):
    c = lambda k: jnp.asarray(sd[f"{name}.{k}"])[None, :, None, None]
    return (x - c("running_mean")) / jnp.sqrt(c("running_var") + 1e-5) * c("weight") + c("bias")

  relu = jax.nn.relu
  x = jnp.asarray(x_nhwc).transpose(0, 3, 1, 2)
  out = {}
  x = out["stem"] = relu(bn(conv(x, "conv1", 2), "bn1"))
  x = out["pool"] = jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 1, 3, 3), (1, 1, 2, 2),
                                          [(0, 0), (0, 0), (1, 1), (1, 1)])
  for li, n in enumerate(blocks):
    for b in range(n):
      p, stride = f"layer{li + 1}.{b}", 2 if (b == 0 and li > 0) else 1
      identity = bn(conv(x, f"{p}.downsample.0", stride), f"{p}.downsample.1") \
          if f"{p}.downsample.0.weight" in sd else x
      if kind == "basic":
        y = relu(bn(conv(x, f"{p}.conv1", stride), f"{p}.bn1"))
        y = bn(conv(y, f"{p}.conv2", 1), f"{p}.bn2")
      else:
        y = relu(bn(conv(x, f"{p}.conv1", 1), f"{p}.bn1"))
        y = relu(bn(conv(y, f"{p}.conv2", stride), f"{p}.bn2"))
        y = bn(conv(y, f"{p}.conv3", 1), f"{p}.bn3")
      x = relu(y + identity)
    out[f"stage{li + 2}"] = x
  return {k: v.transpose(0, 2, 3, 1) for k, v in out.items()}


@pytest.mark.parametrize("depth", [18, 50, 101])
def test_torchvision_key_map_accounts_for_every_key(depth):
  sd = _tv_state_dict(depth, np.random.default_rng(depth), width=8)
  variables, report = convert.from_torchvision(sd, depth, with_report=True)
  assert report.ok
  head_and_counters = {k for k in sd if k.startswith("fc.") or k.endswith("num_batches_tracked")}
  assert set(report.ignored) == head_and_counters
  assert set(report.converted) == set(sd) - head_and_counters
  assert len(report.converted) == len(set(report.converted))
  p, s = variables["params"], variables["batch_stats"]
  np.testing.assert_array_equal(p["stage3_block1"]["conv2"]["kernel"], sd["layer2.0.conv2.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(s["stage2_block1"]["bn1"]["var"], sd["layer1.0.bn1.running_var"])
  np.testing.assert_array_equal(p["bn1"]["scale"], sd["bn1.weight"])
  if depth == 50:
    np.testing.assert_array_equal(s["stage5_block1"]["proj_bn"]["mean"], sd["layer4.0.downsample.1.running_mean"])
  init = jax.eval_shape(resnet.ResNet(depth=depth, variant="torchvision", width=8).init, jax.random.key(0),
                        jnp.zeros((1, 32, 32, 3)))
  assert jax.tree.structure(init) == jax.tree.structure(variables)
  jax.tree.map(lambda a, b: np.testing.assert_equal(a.shape, b.shape), init, variables)


def _apply(model, variables, x):
  return jax.jit(functools.partial(model.apply, return_stages=True))(variables, x)


def test_torchvision_variant_matches_reference_forward():
  """Basic blocks here; bottlenecks in test_two_stream_flow_checkpoint_layout."""
  sd = _tv_state_dict(18, np.random.default_rng(1), width=8)
  x = np.asarray(resnet.normalize(_images(), "torchvision"))
  got = _apply(resnet.ResNet(depth=18, variant="torchvision", width=8), convert.from_torchvision(sd, 18), x)
  ref = _tv_reference(sd, x, 18)
  errors = {k: _rel_err(got[k], ref[k]) for k in ref}
  assert max(errors.values()) <= TOL, errors


def test_two_stream_flow_checkpoint_layout(tmp_path):
  """A UCF101 two-stream flow net: 20-channel 'conv1_custom', 'fc_custom', DataParallel prefix, wrapper."""
  from safetensors.numpy import save_file
  sd = _tv_state_dict(50, np.random.default_rng(2), width=8, in_channels=20, classes=101)
  renamed = {("module." + k.replace("conv1.", "conv1_custom.", 1) if k.startswith("conv1.") else
              "module." + k.replace("fc.", "fc_custom.", 1)): v for k, v in sd.items()}
  wrapped = {"epoch": 3, "best_prec1": 81.0, "state_dict": renamed}
  variables, report = convert.from_torchvision(wrapped, 50, with_report=True)
  assert report.ok and "module.fc_custom.weight" in report.ignored
  assert variables["params"]["conv1"]["kernel"].shape == (7, 7, 20, 8)
  # Smooth synthetic flow: a ramp in u, a bump in v, over 10 stacked steps (128 = no motion).
  yy, xx = np.mgrid[0:64, 0:64] / 63.0
  steps = [np.stack([128 + 60 * (xx - 0.5) * t, 128 + 80 * np.exp(-((yy - 0.5) ** 2) * 8) * t], -1)
           for t in np.linspace(0.2, 1.0, 10)]
  flow = np.stack([np.concatenate(steps, -1), np.concatenate(steps[::-1], -1)]).astype(np.float32)
  x = np.asarray(resnet.normalize(flow, "flow"))
  got = _apply(resnet.ResNet(depth=50, variant="torchvision", in_channels=20, width=8), variables, x)
  ref = _tv_reference(sd, x, 50)
  errors = {k: _rel_err(got[k], ref[k]) for k in ref}
  assert max(errors.values()) <= TOL, errors

  path = tmp_path / "flow.safetensors"
  save_file(renamed, str(path))
  jax.tree.map(np.testing.assert_array_equal, convert.from_torchvision(path, 50), variables)


def test_torchvision_missing_unexpected_misshaped():
  sd = _tv_state_dict(18, np.random.default_rng(4), width=8)
  missing = dict(sd)
  del missing["layer3.1.bn2.running_var"]
  with pytest.raises(CheckpointError, match="stage4_block2/bn2/var"):
    convert.from_torchvision(missing, 18)
  _, report = convert.from_torchvision(missing, 18, strict=False, with_report=True)
  assert report.missing == ("batch_stats/stage4_block2/bn2/var",) and not report.unexpected

  extra = {**sd, "layer5.0.conv1.weight": np.zeros((8, 8, 3, 3), np.float32), "conv1.bias": np.zeros(8, np.float32)}
  with pytest.raises(CheckpointError, match="unexpected"):
    convert.from_torchvision(extra, 18)
  _, report = convert.from_torchvision(extra, 18, strict=False, with_report=True)
  assert set(report.unexpected) == {"layer5.0.conv1.weight", "conv1.bias"} and not report.missing

  # ResNet-18 weights are not a ResNet-34.
  with pytest.raises(CheckpointError, match="ResNet-34"):
    convert.from_torchvision(sd, 34)

  bad = {**sd, "layer2.0.conv2.weight": np.zeros((16, 16, 3, 1), np.float32)}
  with pytest.raises(CheckpointError, match=r"layer2.0.conv2.weight has shape \(16, 16, 3, 1\)"):
    convert.from_torchvision(bad, 18)


def test_torch_pickle_without_torch_is_a_clear_error(tmp_path):
  if importlib.util.find_spec("torch") is not None:
    pytest.skip("torch is installed; the pickle path is exercised by the torch reference test")
  path = tmp_path / "model_best.pth.tar"
  path.write_bytes(b"PK")
  with pytest.raises(CheckpointError, match="needs torch"):
    convert.from_torchvision(path, 101)


def test_torchvision_matches_torch_reference(tmp_path):
  torch = pytest.importorskip("torch")
  torchvision = pytest.importorskip("torchvision")
  net = torchvision.models.resnet50(weights=None).eval()
  g = torch.Generator().manual_seed(0)
  with torch.no_grad():
    for m in net.modules():
      if isinstance(m, torch.nn.BatchNorm2d):
        c = m.num_features
        m.weight.copy_(torch.rand(c, generator=g) + 0.5)
        m.bias.copy_(torch.randn(c, generator=g) * 0.2)
        m.running_mean.copy_(torch.randn(c, generator=g) * 0.2)
        m.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.5)
  path = tmp_path / "resnet50.pth"
  torch.save(net.state_dict(), path)
  x = np.asarray(resnet.normalize(_images(), "torchvision"))
  with torch.no_grad():
    t = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
    ref = {"stem": net.relu(net.bn1(net.conv1(t)))}
    ref["pool"] = t = net.maxpool(ref["stem"])
    for s, layer in enumerate((net.layer1, net.layer2, net.layer3, net.layer4)):
      t = layer(t)
      ref[f"stage{s + 2}"] = t.numpy().transpose(0, 2, 3, 1)
    ref["features"] = net.avgpool(t).flatten(1).numpy()
  ref["stem"], ref["pool"] = (ref[k].numpy().transpose(0, 2, 3, 1) for k in ("stem", "pool"))
  variables = convert.from_torchvision(path, 50)
  got = resnet.ResNet(depth=50, variant="torchvision").apply(variables, x, return_stages=True)
  errors = {k: _rel_err(got[k], ref[k]) for k in ref}
  print("torchvision ResNet50 relative max-abs error:", {k: f"{e:.2e}" for k, e in errors.items()})
  assert max(errors.values()) <= TOL, errors

  # A training checkpoint as action-recognition code saves it: DataParallel names inside a wrapper.
  optimizer = torch.optim.SGD(net.parameters(), lr=0.01, momentum=0.9)
  wrapped = tmp_path / "model_best.pth.tar"
  torch.save({"epoch": 3, "best_prec1": 81.5, "optimizer": optimizer.state_dict(),
              "state_dict": {f"module.{k}": v for k, v in net.state_dict().items()}}, wrapped)
  jax.tree.map(np.testing.assert_array_equal, convert.from_torchvision(wrapped, 50), variables)


def test_inflate_conv1_averages_rgb_filters():
  v = convert.from_torchvision(_tv_state_dict(18, np.random.default_rng(5), width=4), 18)
  inflated = convert.inflate_conv1(v, 20)
  k3, k20 = v["params"]["conv1"]["kernel"], inflated["params"]["conv1"]["kernel"]
  assert k20.shape == (7, 7, 20, 4) and v["params"]["conv1"]["kernel"].shape == (7, 7, 3, 4)
  for c in range(20):
    np.testing.assert_allclose(k20[:, :, c], (k3[:, :, 0] + k3[:, :, 1] + k3[:, :, 2]) / 3, rtol=1e-6)
  assert inflated["params"]["stage2_block1"] is v["params"]["stage2_block1"]
  # A flow stack whose 20 channels all equal g responds as the RGB net to (g, g, g) scaled by 20/3.
  g = np.random.default_rng(0).normal(size=(1, 32, 32, 1)).astype(np.float32)
  net3 = resnet.ResNet(depth=18, variant="torchvision", width=4)
  net20 = resnet.ResNet(depth=18, variant="torchvision", width=4, in_channels=20)
  out20 = _apply(net20, inflated, np.repeat(g, 20, -1))["stage5"]
  out3 = _apply(net3, v, np.repeat(g * 20 / 3, 3, -1))["stage5"]
  np.testing.assert_allclose(out20, out3, rtol=1e-4, atol=1e-4)
