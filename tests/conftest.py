"""Shared test settings: deterministic, small, CPU."""

import pytest
import torch

from reflectdepth.networks import DepthNet, PoseNet, SegmentationNet
from reflectdepth.training.export import export_networks


@pytest.fixture
def one_thread():
    """One torch thread for the test (restored after): small tensors, no oversubscription.
    Modules opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True, scope="session")
def _onnx_cache(tmp_path_factory):
    """``predict``'s ONNX graphs (reflectdepth.lean) go to a temporary cache, not ~/.cache."""
    mp = pytest.MonkeyPatch()
    mp.setenv("REFLECTDEPTH_CACHE", str(tmp_path_factory.mktemp("onnx_cache")))
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def _seed_everything():
    torch.manual_seed(0)
    yield


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A randomly initialised, tiny seg + depth + pose export (64x32 network input)."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    nets = {
        "segmentation": SegmentationNet(width=4),
        "depth": DepthNet(width=4, init_depth=10.0),
        "pose": PoseNet(),
    }
    return export_networks(
        tmp_path_factory.mktemp("model") / "model", nets, {"input_size": [64, 32]}
    )
