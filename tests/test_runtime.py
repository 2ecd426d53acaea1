"""The numpy runtime of the shipped networks against torch, and rigging without torch."""
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

from scanrig.orient import WEIGHTS as ORIENT_WEIGHTS, OrientConfig, turn_slices
from scanrig.refine import WEIGHTS as REFINE_WEIGHTS
from scanrig.runtime import FacingViT, JointRefiner, PointMLP, PointNet, read_checkpoint
from scanrig.segment import WEIGHTS as SEGMENT_WEIGHTS, SegmentConfig, build_graph, normalise

torch = pytest.importorskip("torch")


def _same_checkpoint(ours, theirs):
    if isinstance(theirs, torch.Tensor):
        assert isinstance(ours, np.ndarray) and ours.dtype == theirs.numpy().dtype
        assert np.array_equal(ours, theirs.numpy())
    elif isinstance(theirs, dict):
        assert list(ours) == list(theirs)
        for key in theirs:
            _same_checkpoint(ours[key], theirs[key])
    else:
        assert ours == theirs


@pytest.mark.parametrize("path", [ORIENT_WEIGHTS, SEGMENT_WEIGHTS, REFINE_WEIGHTS])
def test_read_checkpoint_reads_what_torch_load_reads(path):
    _same_checkpoint(read_checkpoint(path), torch.load(path, map_location="cpu", weights_only=False))


def test_read_checkpoint_refuses_code(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"net": {"w": torch.zeros(2)}, "call": print}, path)
    with pytest.raises(Exception, match="may not hold .*print"):
        read_checkpoint(path)


def test_orientation_networks_match_torch():
    from scanrig.orient import build_models

    state = torch.load(ORIENT_WEIGHTS, map_location="cpu", weights_only=False)
    ours = read_checkpoint(ORIENT_WEIGHTS)
    config = OrientConfig(**state["config"])
    nets = dict(zip(("up", "facing", "refine", "flip"), build_models(config)))
    for key, net in nets.items():
        net.load_state_dict(state[key])
        net.eval()
    rng = np.random.default_rng(0)
    points = rng.normal(size=(3, 700, 4)).astype(np.float32)
    images = (rng.random((3, config.slices, config.image, config.image)) > 0.8).astype(np.float32)
    with torch.no_grad():
        for key in ("up", "refine", "flip"):
            expected = nets[key](torch.from_numpy(points)).numpy()
            assert np.allclose(PointNet(ours[key])(points), expected, atol=1e-4)
        merged, per_slice = nets["facing"](torch.from_numpy(images))
    our_merged, our_per_slice = FacingViT(ours["facing"], config)(images)
    assert np.allclose(our_merged, merged.numpy(), atol=1e-4)
    assert np.allclose(our_per_slice, per_slice.numpy(), atol=1e-4)


def test_segmentation_network_matches_torch():
    from scanrig.segment import build_model, graph_tensors

    state = torch.load(SEGMENT_WEIGHTS, map_location="cpu", weights_only=False)
    config = SegmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in state["config"].items()})
    net = build_model(config)
    net.load_state_dict(state["net"])
    net.eval()
    rng = np.random.default_rng(1)
    points = rng.normal(size=(1500, 3)) * [0.2, 0.8, 0.1]
    radii = rng.uniform(0.01, 0.05, len(points))
    graphs = [build_graph(points, radii, config), build_graph(points * [-1, 1, 1], radii, config)]
    x = np.stack([normalise(points, radii), normalise(points * [-1, 1, 1], radii)])
    with torch.no_grad():
        logits, attention, offset = net(torch.from_numpy(x), graph_tensors(graphs))
    arrays = {key: np.stack([g.arrays()[key] for g in graphs]) for key in graphs[0].arrays()}
    our_logits, our_attention, our_offset = PointMLP(read_checkpoint(SEGMENT_WEIGHTS)["net"], config)(x, arrays)
    assert np.allclose(our_logits, logits.numpy().transpose(0, 2, 1), atol=1e-3)
    assert np.allclose(our_attention, attention.numpy(), atol=1e-5)
    assert np.allclose(our_offset, offset.numpy().transpose(0, 2, 1), atol=1e-4)


def test_refinement_network_matches_torch():
    from scanrig.refine import CONTEXT_FEATURES, NEIGHBOURS, POINT_FEATURES, build_net

    net = build_net()
    net.load_state_dict(torch.load(REFINE_WEIGHTS, map_location="cpu", weights_only=False)["net"])
    net.eval()
    rng = np.random.default_rng(3)
    points = rng.normal(size=(42, NEIGHBOURS, POINT_FEATURES)).astype(np.float32)
    context = rng.normal(size=(42, CONTEXT_FEATURES)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(points), torch.from_numpy(context)).numpy()
    assert np.allclose(JointRefiner(read_checkpoint(REFINE_WEIGHTS)["net"])(points, context), expected, atol=1e-4)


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
