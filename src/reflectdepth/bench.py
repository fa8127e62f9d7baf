"""``reflectdepth bench``: parameters, FLOPs, latency and memory per pipeline stage.

Stages (random-initialised networks of a config, batch 1 unless said):

* ``segmentation``, ``depth``, ``pose``: the three network forwards;
* ``plane``: plane depth completion (``plane_depth`` + the water-pixel select);
* ``predict``: the whole :class:`~reflectdepth.predictor.Predictor` on a uint8 image
  (resize, segmentation, depth, pose, plane completion, tensors → numpy), no file I/O;
* ``warp_loss``: reflection warp + photometric loss + backward to depth and pose;
* ``train_step``: one training step of :class:`~reflectdepth.training.depth.DepthSystem`
  (depth + pose forward, warp, loss, backward, Adam and SGD steps) at ``train_batch``.

Each is measured as plain eager fp32 (``torch.no_grad``, NCHW) and under the *levers*
(``torch.inference_mode``, channels-last, bf16 autocast where the CPU has native bf16, fp16
autocast on CUDA, optionally ``torch.compile`` and onnxruntime), all in the same run.
Reported per stage and lever: median latency over ``repeats`` runs after ``warmup`` runs,
FLOPs (``torch.utils.flop_counter.FlopCounterMode``: 2 per multiply-add, convolutions and
matrix products only), achieved GFLOP/s and its fraction of the machine's matmul rate
measured in the same run (:func:`matmul_rate`; the bf16/fp16 rate for those levers), peak
tensor memory (every storage an op allocates, tracked until freed; on CUDA
``max_memory_allocated``), the process's RSS growth and minor page faults per call.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import platform
import resource
import statistics
import time
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import FlopCounterMode

from reflectdepth.errors import UserError

STAGES = ("segmentation", "depth", "pose", "plane", "predict", "warp_loss", "train_step")
NETWORK_STAGES = ("segmentation", "depth", "pose")
#: Lever name -> settings. ``eager_fp32`` is the reference every lever is compared with.
LEVERS: dict[str, dict[str, Any]] = {
    "eager_fp32": {},
    "inference_mode": {"inference": True},
    "channels_last": {"inference": True, "channels_last": True},
    "bf16": {"inference": True, "bf16": True},
    "bf16_channels_last": {"inference": True, "bf16": True, "channels_last": True},
    "compile": {"inference": True, "compile": True},
    "compile_bf16_channels_last": {"inference": True, "compile": True, "bf16": True,
                                   "channels_last": True},
    "onnx": {"onnx": True},
    "fp16": {"inference": True, "fp16": True},  # CUDA only
    "fp16_channels_last": {"inference": True, "fp16": True, "channels_last": True},
}  # fmt: skip
DEFAULT_LEVERS = ("eager_fp32", "inference_mode", "channels_last", "bf16", "bf16_channels_last")
#: Levers that make sense for training stages (no inference mode, no ONNX).
TRAIN_LEVERS = ("eager_fp32", "channels_last", "bf16", "bf16_channels_last", "fp16")


@dataclasses.dataclass(frozen=True)
class BenchSpec:
    """What to benchmark: network widths, size ``(W, H)``, pose head, training batch.

    The presets mirror ``configs/cpu.yaml`` + ``configs/seg_cpu.yaml`` and
    ``configs/paper.yaml`` + ``configs/seg_paper.yaml`` (a test keeps them in sync).
    """

    name: str
    size: tuple[int, int]
    seg_width: int
    depth_width: int
    pose: str = "mirror"
    train_batch: int = 1
    loss: str = "passim+l1"
    kernel: int = 5

    def with_size(self, size: tuple[int, int] | None) -> BenchSpec:
        return self if size is None else dataclasses.replace(self, size=tuple(size))


PRESETS = {
    "cpu": BenchSpec("cpu", (256, 128), seg_width=16, depth_width=16, pose="mirror"),
    "paper": BenchSpec("paper", (1024, 512), seg_width=64, depth_width=64, pose="free"),
}


def resolve_spec(config: str | os.PathLike | None = "cpu", size: Sequence[int] | None = None,
                 train_batch: int | None = None) -> BenchSpec:  # fmt: skip
    """A :class:`BenchSpec` from a preset name (``cpu``, ``paper``) or a depth config YAML
    (its ``width``, ``size``, ``pose``, ``loss``, ``kernel``; the segmentation width equals
    the depth width). ``size`` ``(W, H)`` and ``train_batch`` override."""
    config = "cpu" if config is None else config
    if str(config) in PRESETS:
        spec = PRESETS[str(config)]
    else:
        from reflectdepth.training.config import load_config

        cfg = load_config("depth", config)
        spec = BenchSpec(
            Path(config).stem, tuple(cfg.size or PRESETS["cpu"].size), cfg.width, cfg.width,
            cfg.pose, 1, cfg.loss, cfg.kernel,
        )  # fmt: skip
    spec = spec.with_size(None if size is None else (int(size[0]), int(size[1])))
    if train_batch is not None:
        if train_batch < 1:
            raise UserError(f"--train-batch must be >= 1, got {train_batch}")
        spec = dataclasses.replace(spec, train_batch=int(train_batch))
    w, h = spec.size
    if w < 32 or h < 32:
        raise UserError(f"--size {w}x{h}: the networks need at least 32x32 pixels")
    return spec


# --------------------------------------------------------------------------------------------
# measuring


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of one call of ``fn`` (FlopCounterMode: 2 per multiply-add; conv and matmul)."""
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return int(counter.get_total_flops())


def time_calls(
    fn: Callable[[], Any], repeats: int, warmup: int, device: torch.device
) -> dict[str, Any]:
    """Latencies (s) of ``repeats`` calls after ``warmup`` calls, and minor page faults per call.

    ``first_s`` is the first warm-up call (includes compilation for compiled levers).
    """
    first = None
    for i in range(warmup):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        if i == 0:
            first = time.perf_counter() - t0
    times = []
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t0)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0
    return {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "times_s": times,
        "first_s": first,
        "page_faults_per_call": faults / repeats,
    }


class TensorMemoryTracker(TorchDispatchMode):
    """Peak bytes of live tensor storages allocated by ops run inside it (any device).

    Every op output's storage is counted once, from the op that makes it until it is freed
    (a weakref finalizer), so the peak is the working set of the computation, independent
    of the allocator's caching. Inputs and parameters made before entering are not counted.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self._sizes: dict[int, int] = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and not t.is_meta:
                storage = t.untyped_storage()
                key, size = storage.data_ptr(), storage.nbytes()
                if size == 0 or key in self._sizes:
                    continue
                self._sizes[key] = size
                self.live += size
                self.peak = max(self.peak, self.live)
                weakref.finalize(storage, self._free, key)
        return out

    def _free(self, key: int) -> None:
        self.live -= self._sizes.pop(key, 0)


def _proc_status_kib(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def _reset_peak_rss() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def measure_memory(fn: Callable[[], Any], device: torch.device) -> dict[str, int | None]:
    """Peak tensor bytes of one call (tracked; CUDA: ``max_memory_allocated`` growth) and the
    process's peak RSS growth during it (bytes; ``None`` where Linux cannot reset the peak).

    RSS growth only counts memory the allocator had to get from the system: memory cached
    from earlier calls (the default allocator set-up keeps freed heap) is not growth.
    """
    result: dict[str, int | None] = {}
    if device.type == "cuda":
        synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        fn()
        synchronize(device)
        result["peak_tensor_bytes"] = int(torch.cuda.max_memory_allocated(device) - base)
    else:
        tracker = TensorMemoryTracker()
        with tracker:
            fn()
        result["peak_tensor_bytes"] = int(tracker.peak)
    rss_before = _proc_status_kib("VmRSS")
    if _reset_peak_rss() and rss_before is not None:
        rss_before = _proc_status_kib("VmRSS")
        fn()
        synchronize(device)
        hwm = _proc_status_kib("VmHWM")
        result["rss_growth_bytes"] = None if hwm is None else max(0, hwm - rss_before) * 1024
    else:
        result["rss_growth_bytes"] = None
    return result


def bf16_supported(device: torch.device) -> bool:
    """Whether bf16 matmuls/convolutions run natively (CPU: AVX512-BF16/AMX via oneDNN)."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def matmul_rate(
    dtype: torch.dtype = torch.float32, n: int | None = None, device: torch.device | str = "cpu",
    min_time: float = 0.5,
) -> dict[str, float]:  # fmt: skip
    """The machine's dense matmul rate: GFLOP/s of ``n × n @ n × n`` (2n³ FLOPs), median of
    repeated products (at least 3, at least ``min_time`` s) after one warm-up."""
    device = torch.device(device)
    n = n or (8192 if device.type == "cuda" else 2048)
    a = torch.rand(n, n, device=device).to(dtype)
    b = torch.rand(n, n, device=device).to(dtype)
    torch.matmul(a, b)
    synchronize(device)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < 3 or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        torch.matmul(a, b)
        synchronize(device)
        times.append(time.perf_counter() - t0)
        if len(times) >= 50:
            break
    median = statistics.median(times)
    return {"gflops": 2.0 * n**3 / median / 1e9, "n": n, "median_s": median}


# --------------------------------------------------------------------------------------------
# stages


def build_networks(spec: BenchSpec, seed: int = 0) -> dict[str, torch.nn.Module]:
    """Random-initialised networks of ``spec`` (eval mode, CPU). The pose head's last layer,
    zero at initialisation, gets small random weights so its outputs vary with the input."""
    from reflectdepth.networks import DepthNet, PoseNet, SegmentationNet

    torch.manual_seed(seed)
    pose = PoseNet(head=spec.pose)
    torch.nn.init.normal_(pose.head[-1].weight, std=0.01)
    return {
        "segmentation": SegmentationNet(width=spec.seg_width).eval(),
        "depth": DepthNet(width=spec.depth_width, init_depth=20.0).eval(),
        "pose": pose.eval(),
    }


def _inputs(spec: BenchSpec, batch: int, device: torch.device) -> dict[str, torch.Tensor]:
    from reflectdepth import geometry

    w, h = spec.size
    gen = torch.Generator().manual_seed(0)
    image = torch.rand(batch, 3, h, w, generator=gen)
    mask = torch.zeros(batch, 1, h, w)
    mask[:, :, int(h * 0.6) :] = 1.0
    K = geometry.default_intrinsics(w, h, batch)
    out = {"image": image, "mask": mask, "K": K, "real": image * (1 - mask),
           "virtual": torch.flip(image, dims=[2])}  # fmt: skip
    return {k: v.to(device) for k, v in out.items()}


def _grad_context(settings: Mapping[str, Any]) -> contextlib.AbstractContextManager:
    return torch.inference_mode() if settings.get("inference") else torch.no_grad()


def _autocast(settings: Mapping[str, Any], device: torch.device) -> Any:
    if settings.get("bf16") or settings.get("fp16"):
        dtype = torch.bfloat16 if settings.get("bf16") else torch.float16
        return torch.autocast(device.type, dtype=dtype)
    return contextlib.nullcontext()


def _peak_name(settings: Mapping[str, Any]) -> str:
    return "bf16" if settings.get("bf16") else "fp16" if settings.get("fp16") else "fp32"


def _prepare_net(
    net: torch.nn.Module, settings: Mapping[str, Any], device: torch.device
) -> torch.nn.Module:
    net = copy.deepcopy(net).to(device)
    if settings.get("channels_last"):
        net = net.to(memory_format=torch.channels_last)
    if settings.get("compile"):
        net = torch.compile(net, options={"freezing": True})
    return net


def _format(x: torch.Tensor, settings: Mapping[str, Any]) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last) if settings.get("channels_last") else x


def network_call(
    name: str, net: torch.nn.Module, inputs: Mapping[str, torch.Tensor],
    settings: Mapping[str, Any], device: torch.device,
) -> Callable[[], Any]:  # fmt: skip
    """A no-argument callable running network ``name`` under lever ``settings``."""
    if settings.get("onnx"):
        from reflectdepth.export import SPECS, onnx_model
        from reflectdepth.runtime import OnnxNetwork

        session = OnnxNetwork(onnx_model(name, net), device)
        feed = {k: inputs[k] for k in SPECS[name]["inputs"]}
        return lambda: session(**feed)
    net = _prepare_net(net, settings, device)
    keys = {"segmentation": ("image",), "depth": ("image", "mask"), "pose": ("real", "virtual")}
    args = [_format(inputs[k], settings) for k in keys[name]]

    def run() -> Any:
        with _grad_context(settings), _autocast(settings, device):
            return net(*args)

    return run


def plane_call(inputs: Mapping[str, torch.Tensor], settings: Mapping[str, Any]) -> Callable:
    from reflectdepth import geometry

    b, _, h, w = inputs["image"].shape
    depth = torch.full_like(inputs["mask"], 5.0)
    normal = torch.tensor([[0.0, 0.98, 0.2]], device=depth.device).expand(b, 3)
    normal = normal / normal.norm(dim=1, keepdim=True)
    distance = torch.ones(b, device=depth.device)
    water = inputs["mask"] > 0.5

    def run() -> torch.Tensor:
        with _grad_context(settings):
            plane = geometry.plane_depth(normal, distance, inputs["K"], h, w).clamp(max=100.0)
            return torch.where(water & (plane > 0), plane, depth)

    return run


def predict_call(
    nets: Mapping[str, torch.nn.Module], spec: BenchSpec, settings: Mapping[str, Any],
    device: torch.device, batch: int = 1,
) -> Callable[[], Any]:  # fmt: skip
    """The Predictor end to end on ``batch`` uint8 images of the spec size (lever settings
    map onto its options; it always runs under ``torch.inference_mode``)."""
    from reflectdepth.predictor import Predictor

    predictor = Predictor(
        {k: copy.deepcopy(v) for k, v in nets.items()}, network_size=spec.size, device=device,
        runtime="onnx" if settings.get("onnx") else "torch",
        precision=_peak_name(settings),
        channels_last=bool(settings.get("channels_last")), compile=bool(settings.get("compile")),
    )  # fmt: skip
    w, h = spec.size
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(batch)]
    return lambda: predictor.predict_batch(images)


def _train_system(spec: BenchSpec, nets: Mapping[str, torch.nn.Module], device: torch.device):
    from reflectdepth.training.depth import DepthSystem

    system = DepthSystem({"width": spec.depth_width, "pose": spec.pose, "loss": spec.loss,
                          "kernel": spec.kernel, "size": list(spec.size)})  # fmt: skip
    system.depth_net.load_state_dict(nets["depth"].state_dict())
    system.pose_net.load_state_dict(nets["pose"].state_dict())
    return system.to(device).train()


def train_step_call(
    nets: Mapping[str, torch.nn.Module], spec: BenchSpec, settings: Mapping[str, Any],
    device: torch.device,
) -> Callable[[], Any]:  # fmt: skip
    """One DepthSystem training step: forward, warp, loss, backward, Adam + SGD steps."""
    system = _train_system(spec, nets, device)
    if settings.get("channels_last"):
        system = system.to(memory_format=torch.channels_last)
    inputs = _inputs(spec, spec.train_batch, device)
    batch = {"image": _format(inputs["image"], settings), "K": inputs["K"],
             "mask": _format(inputs["mask"], settings)}  # fmt: skip
    adam = torch.optim.Adam(system.depth_net.parameters(), lr=1e-4)
    sgd = torch.optim.SGD(system.pose_net.parameters(), lr=1e-3, momentum=0.9)

    def run() -> torch.Tensor:
        with _autocast(settings, device):
            loss = system.shared_step(batch)["loss"]
        adam.zero_grad(set_to_none=True)
        sgd.zero_grad(set_to_none=True)
        loss.backward()
        adam.step()
        sgd.step()
        return loss.detach()

    return run


def warp_loss_call(spec: BenchSpec, settings: Mapping[str, Any], device: torch.device) -> Callable:
    """Reflection warp + photometric loss (config's loss and kernel) + backward."""
    from reflectdepth import geometry, warp
    from reflectdepth.losses import masked_mean, photometric_error

    inputs = _inputs(spec, spec.train_batch, device)
    image, mask, K = inputs["image"], inputs["mask"], inputs["K"]
    b = image.shape[0]
    normal = torch.tensor([[0.0, 1.0, 0.0]], device=device).expand(b, 3).contiguous()
    depth0 = torch.full_like(mask, 20.0)

    def run() -> torch.Tensor:
        depth = depth0.clone().requires_grad_(True)
        distance = torch.ones(b, device=device, requires_grad=True)
        R, t = geometry.mirror_pose(normal, distance)
        warped, valid = warp.reflection_warp(image, depth, K, R, t, mask)
        keep = 1.0 - mask
        pe = photometric_error(image * keep, warped * keep, spec.loss, 0.75, spec.kernel)
        loss = masked_mean(pe, valid * keep)
        loss.backward()
        return loss.detach()

    return run


# --------------------------------------------------------------------------------------------
# the benchmark


def machine_info(device: torch.device) -> dict[str, Any]:
    """CPU model, cores, threads, torch version, CPU capability (and GPU name)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "device": str(device),
        "load_average_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def _lever_names(
    levers: Iterable[str] | None, bf16: bool, stage: str, cuda: bool = False
) -> list[str]:
    names = list(DEFAULT_LEVERS if levers is None else levers)
    unknown = [n for n in names if n not in LEVERS]
    if unknown:
        raise UserError(f"unknown lever(s) {', '.join(unknown)}; valid: {', '.join(LEVERS)}")
    if "eager_fp32" not in names:
        names.insert(0, "eager_fp32")
    if not bf16:
        names = [n for n in names if not LEVERS[n].get("bf16")]
    if not cuda:  # fp16 autocast is a GPU lever (CPU fp16 convolutions are emulated)
        names = [n for n in names if not LEVERS[n].get("fp16")]
    if stage in ("warp_loss", "train_step"):
        names = [n for n in names if n in TRAIN_LEVERS] if stage == "train_step" else ["eager_fp32"]
    if stage == "plane":
        names = [n for n in names if n in ("eager_fp32", "inference_mode")]
    if stage == "predict":
        names = [n for n in names if n != "inference_mode"]  # the Predictor always uses it
    return names


def run_bench(
    spec: BenchSpec,
    *,
    device: str | torch.device = "cpu",
    repeats: int = 5,
    warmup: int = 2,
    stages: Sequence[str] = STAGES,
    levers: Iterable[str] | None = None,
    predict_batch: int = 4,
    measure_memory_: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Benchmark ``stages`` of ``spec`` under ``levers`` (module docstring); JSON-ready dict.

    ``predict_batch`` > 1 adds a ``predict_batched`` stage (``predict_batch`` images in one
    call, latency per image) to measure batching over folder images. ``progress`` is
    called with a line per measurement (the CLI prints it).
    """
    from reflectdepth.predict_options import resolve_device

    device = resolve_device(device)
    if repeats < 1 or warmup < 0:
        raise UserError(f"--repeats must be >= 1 and warm-up >= 0, got {repeats}, {warmup}")
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise UserError(f"unknown stage(s) {', '.join(unknown)}; valid: {', '.join(STAGES)}")
    say = progress or (lambda _: None)
    bf16 = bf16_supported(device)
    say("matmul rate (fp32)")
    rates = {"fp32": matmul_rate(torch.float32, device=device)}
    if bf16:
        say("matmul rate (bf16)")
        rates["bf16"] = matmul_rate(torch.bfloat16, device=device)
    if device.type == "cuda":
        say("matmul rate (fp16)")
        rates["fp16"] = matmul_rate(torch.float16, device=device)
    nets = build_networks(spec)
    inputs = _inputs(spec, 1, device)
    from reflectdepth import runtime

    result: dict[str, Any] = {
        "spec": dataclasses.asdict(spec),
        "machine": machine_info(device),
        "allocator": runtime.allocator_state(),
        "matmul": rates,
        "bf16_supported": bf16,
        "repeats": repeats,
        "warmup": warmup,
        "stages": {},
    }
    plan = list(stages)
    if "predict" in plan and predict_batch > 1:
        plan.insert(plan.index("predict") + 1, "predict_batched")
    for stage in plan:
        base = "predict" if stage == "predict_batched" else stage
        names = _lever_names(levers, bf16, base, device.type == "cuda")
        entry: dict[str, Any] = {"levers": {}}
        if base in NETWORK_STAGES:
            entry["params"] = sum(p.numel() for p in nets[base].parameters())
        batch = predict_batch if stage == "predict_batched" else 1
        if base in ("train_step", "warp_loss"):
            batch = spec.train_batch
        entry["batch"] = batch
        for lever in names:
            settings = LEVERS[lever]
            say(f"{stage} / {lever}")
            fn = _stage_call(base, nets, spec, inputs, settings, device, batch)
            if "flops" not in entry:
                entry["flops"] = count_flops(fn)
            timing = time_calls(fn, repeats, warmup, device)
            per_image = timing["median_s"] / batch
            ceiling = rates[_peak_name(settings)]["gflops"]
            rate = entry["flops"] / timing["median_s"] / 1e9 if timing["median_s"] > 0 else 0.0
            record = {**timing, "per_image_s": per_image, "gflops_per_s": rate,
                      "fraction_of_peak": rate / ceiling if ceiling > 0 else math.nan,
                      "peak": _peak_name(settings)}  # fmt: skip
            if measure_memory_:
                record.update(measure_memory(fn, device))
            entry["levers"][lever] = record
            del fn
        ref = entry["levers"]["eager_fp32"]["median_s"]
        for record in entry["levers"].values():
            record["speedup_vs_eager_fp32"] = ref / record["median_s"] if record["median_s"] else 0
        best = min(entry["levers"], key=lambda k: entry["levers"][k]["median_s"])
        entry["best_lever"] = best
        result["stages"][stage] = entry
    return result


def _stage_call(
    stage: str, nets: Mapping[str, torch.nn.Module], spec: BenchSpec,
    inputs: Mapping[str, torch.Tensor], settings: Mapping[str, Any], device: torch.device,
    batch: int,
) -> Callable[[], Any]:  # fmt: skip
    if stage in NETWORK_STAGES:
        return network_call(stage, nets[stage], inputs, settings, device)
    if stage == "plane":
        return plane_call(inputs, settings)
    if stage == "predict":
        return predict_call(nets, spec, settings, device, batch)
    if stage == "warp_loss":
        return warp_loss_call(spec, settings, device)
    return train_step_call(nets, spec, settings, device)


# --------------------------------------------------------------------------------------------
# report


def _mib(value: int | None) -> str:
    return "-" if value is None else f"{value / 2**20:.0f}"


def format_table(result: Mapping[str, Any]) -> str:
    """Human-readable tables: the machine ceiling, the stages (eager fp32), every lever."""
    spec, m = result["spec"], result["machine"]
    rates = result["matmul"]
    lines = [
        f"reflectdepth bench: config {spec['name']}, {spec['size'][0]}x{spec['size'][1]}, "
        f"widths seg {spec['seg_width']} / depth {spec['depth_width']}, pose {spec['pose']}",
        f"machine: {m['cpu']}, {m['cores']} cores, {m['torch_threads']} threads, torch "
        f"{m['torch']} ({m['cpu_capability']}), device {m['device']}"
        + (f" ({m['gpu']})" if m.get("gpu") else ""),
        f"allocator: {result['allocator']['mode']}; load average at start "
        f"{m['load_average_at_start']:.2f}",
        "matmul ceiling: "
        + ", ".join(f"{k} {v['gflops']:.0f} GFLOP/s (n={v['n']})" for k, v in rates.items()),
        "",
        f"{'stage':<16}{'batch':>6}{'params':>10}{'GFLOP':>10}{'fp32 ms':>10}{'GFLOP/s':>9}"
        f"{'%peak':>7}{'best lever':>22}{'ms':>9}{'x':>6}{'%peak':>7}{'tensor MiB':>11}",
    ]
    for name, e in result["stages"].items():
        ref, best = e["levers"]["eager_fp32"], e["levers"][e["best_lever"]]
        params = f"{e['params'] / 1e6:.2f}M" if "params" in e else "-"
        lines.append(
            f"{name:<16}{e['batch']:>6}{params:>10}{e['flops'] / 1e9:>10.2f}"
            f"{ref['median_s'] * 1e3:>10.1f}{ref['gflops_per_s']:>9.1f}"
            f"{ref['fraction_of_peak'] * 100:>6.0f}%{e['best_lever']:>22}"
            f"{best['median_s'] * 1e3:>9.1f}{best['speedup_vs_eager_fp32']:>6.2f}"
            f"{best['fraction_of_peak'] * 100:>6.0f}%{_mib(ref.get('peak_tensor_bytes')):>11}"
        )
    lines += [
        "",
        f"{'stage':<16}{'lever':<28}{'median ms':>10}{'per image':>10}{'x fp32':>8}"
        f"{'GFLOP/s':>9}{'%peak':>7}{'faults':>9}{'tensor MiB':>11}{'RSS+ MiB':>9}",
    ]
    for name, e in result["stages"].items():
        for lever, r in e["levers"].items():
            lines.append(
                f"{name:<16}{lever:<28}{r['median_s'] * 1e3:>10.1f}{r['per_image_s'] * 1e3:>10.1f}"
                f"{r['speedup_vs_eager_fp32']:>8.2f}{r['gflops_per_s']:>9.1f}"
                f"{r['fraction_of_peak'] * 100:>6.0f}%{r['page_faults_per_call']:>9.0f}"
                f"{_mib(r.get('peak_tensor_bytes')):>11}{_mib(r.get('rss_growth_bytes')):>9}"
            )
    lines.append(
        "\n%peak: achieved GFLOP/s over the matmul rate above (bf16/fp16 rate for those "
        "levers); "
        "FLOPs count convolutions and matrix products (2 per multiply-add)."
    )
    return "\n".join(lines)
