"""The shipped ONNX networks against their torch checkpoints, and rigging without torch."""
import dataclasses
import hashlib
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from scanrig.orient import WEIGHTS as ORIENT_WEIGHTS, OrientationModel, OrientConfig, turn_slices
from scanrig.refine import CONTEXT_FEATURES, POINT_FEATURES, WEIGHTS as REFINE_WEIGHTS, RefineModel
from scanrig.runtime import Network, exported
from scanrig.segment import WEIGHTS as SEGMENT_WEIGHTS, SegmentConfig, SegmentModel, build_graph, normalise

torch = pytest.importorskip("torch")
nets = pytest.importorskip("scanrig.nets")


def _checkpoint(path):
    return torch.load(path, map_location="cpu", weights_only=False)


@pytest.mark.parametrize("checkpoint", [ORIENT_WEIGHTS, SEGMENT_WEIGHTS, REFINE_WEIGHTS])
def test_shipped_onnx_files_are_exports_of_the_shipped_checkpoints(checkpoint):
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    names = ("up", "facing", "refine", "flip") if checkpoint == ORIENT_WEIGHTS else (None,)
    for name in names:
        assert Network(exported(checkpoint, name)).meta["checkpoint_sha256"] == digest, \
            f"{exported(checkpoint, name).name} is stale: python -m scanrig.nets {checkpoint.name}"


def test_orientation_networks_match_torch():
    state = _checkpoint(ORIENT_WEIGHTS)
    config = OrientConfig(**state["config"])
    model = OrientationModel.load()
    assert model.config == config
    torch_nets = {"up": nets.UpNet(), "refine": nets.UpNet(), "flip": nets.UpNet(4),
                  "facing": nets.FacingViT(**dataclasses.asdict(config))}
    for key, net in torch_nets.items():
        net.load_state_dict(state[key])
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3, 700, 4)).astype(np.float32)   # not the export's example shape
    images = (rng.random((5, config.slices, config.image, config.image)) > 0.8).astype(np.float32)
    for key, ours in (("up", model.up_net), ("refine", model.refine_net), ("flip", model.flip_net)):
        assert np.allclose(ours(points), nets.as_function(torch_nets[key])(points), atol=1e-4)
    for ours, theirs in zip(model.facing_net(images), nets.as_function(torch_nets["facing"])(images)):
        assert np.allclose(ours, theirs, atol=1e-4)


def test_facing_encoder_is_torchs_transformer_encoder():
    """nets.Encoder keeps nn.TransformerEncoder's parameters and answers (the class
    token), though its last layer updates that token alone."""
    config = OrientConfig()
    layer = torch.nn.TransformerEncoderLayer(config.dim, config.heads, config.mlp_dim, dropout=0.0,
                                             batch_first=True, norm_first=True)
    reference = torch.nn.TransformerEncoder(layer, config.depth, enable_nested_tensor=False).eval()
    ours = nets.Encoder(dim=config.dim, depth=config.depth, heads=config.heads, mlp_dim=config.mlp_dim)
    ours.load_state_dict(reference.state_dict())
    x = torch.randn(6, 65, config.dim)
    with torch.no_grad():
        assert torch.allclose(ours.eval()(x), reference(x)[:, 0], atol=1e-5)


def test_segmentation_network_matches_torch():
    state = _checkpoint(SEGMENT_WEIGHTS)
    config = SegmentConfig.from_dict(state["config"])
    net = nets.PointMLPSegmenter(**dataclasses.asdict(config))
    net.load_state_dict(state["net"])
    model = SegmentModel.load()
    assert model.config == config and np.allclose(model.template, state["template"])
    rng = np.random.default_rng(1)
    points = rng.normal(size=(1500, 3)) * [0.2, 0.8, 0.1]
    radii = rng.uniform(0.01, 0.05, len(points))
    graphs = [build_graph(points, radii, config), build_graph(points * [-1, 1, 1], radii, config)]
    x = np.stack([normalise(points, radii), normalise(points * [-1, 1, 1], radii)])
    arrays = {key: np.stack([g.arrays()[key] for g in graphs]) for key in graphs[0].arrays()}
    ours, theirs = model.net(x, arrays), nets.as_function(net)(x, arrays)
    for a, b, atol in zip(ours, theirs, (1e-3, 1e-4, 1e-4)):
        assert a.shape == b.shape and np.allclose(a, b, atol=atol)


def test_refinement_network_matches_torch():
    net = nets.RefineNet(point_features=POINT_FEATURES, context_features=CONTEXT_FEATURES)
    net.load_state_dict(_checkpoint(REFINE_WEIGHTS)["net"])
    rng = np.random.default_rng(3)
    points = rng.normal(size=(10, 30, POINT_FEATURES)).astype(np.float32)
    context = rng.normal(size=(10, CONTEXT_FEATURES)).astype(np.float32)
    assert np.allclose(RefineModel.load().net(points, context), nets.as_function(net)(points, context), atol=1e-4)


def test_turn_slices_samples_as_torch_grid_sample():
    rng = np.random.default_rng(2)
    images = (rng.random((5, 8, 64, 64)) > 0.7).astype(np.float32)
    yaws = rng.normal(size=(5, 2)).astype(np.float32)
    angle = rng.uniform(0, 2 * np.pi, 5)
    turned, target = turn_slices(images, yaws, angle)
    c, s = torch.cos(torch.from_numpy(angle)).float(), torch.sin(torch.from_numpy(angle)).float()
    theta = torch.zeros(5, 2, 3)
    theta[:, 0, 0], theta[:, 0, 1], theta[:, 1, 0], theta[:, 1, 1] = c, -s, s, c
    grid = torch.nn.functional.affine_grid(theta, (5, 8, 64, 64), align_corners=False)
    expected = torch.nn.functional.grid_sample(torch.from_numpy(images), grid, align_corners=False) > 0.5
    assert np.mean(turned != expected.numpy()) < 1e-4  # a pixel at exactly 0.5 may round either way
    a = angle[:, None]
    assert np.allclose(target, np.hstack([np.cos(a) * yaws[:, :1] + np.sin(a) * yaws[:, 1:],
                                          -np.sin(a) * yaws[:, :1] + np.cos(a) * yaws[:, 1:]]), atol=1e-6)


@pytest.mark.slow  # a fresh interpreter
def test_rigging_never_imports_torch(tmp_path):
    """The command rigs the bundled example with torch made unimportable, as where it is
    not installed (an import hook refuses it: a None in sys.modules would read to
    scipy's array-API checks as a torch that is loaded)."""
    script = ("import sys\n"
              "class NoTorch:\n"
              "    def find_spec(self, name, path=None, target=None):\n"
              "        if name.split('.')[0] == 'torch':\n"
              "            raise ModuleNotFoundError(\"No module named 'torch'\", name=name)\n"
              "sys.meta_path.insert(0, NoTorch())\n"
              "from scanrig.cli import main\n"
              f"code = main(['rig', 'examples/scan.ply', '--out', {str(tmp_path)!r}])\n"
              "assert 'torch' not in sys.modules\n"
              "sys.exit(code)\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "scan.rig.glb").stat().st_size > 0 and (tmp_path / "scan.rig.json").exists()
