"""Process set-up for fast CPU inference, and the onnxruntime session wrappers.

**Allocator.** With glibc's default ``malloc`` every tensor above the mmap threshold (at most
32 MiB) is a fresh ``mmap``: its pages fault in on first touch and go back to the kernel on
``free``, so a large U-Net forward pays one page fault per 4 KiB of activations, every call
(DESIGN §9: ~1.4M faults, 1.4–2× slower). glibc reads its tunables only at start-up, so
the command-line entry re-executes itself once (:func:`maybe_reexec`) with an environment
from :func:`allocator_env`:

* ``tunables`` (the default, works with any glibc ≥ 2.26): ``GLIBC_TUNABLES`` with
  ``mmap_max=0`` (large blocks come from the heap, which is reused), a large
  ``trim_threshold`` (freed memory is kept for the next forward) and a ``top_pad`` (the heap
  grows in big steps);
* ``jemalloc`` / ``tcmalloc``: ``LD_PRELOAD`` of that library when it is installed;
* ``system`` (or ``off``): leave the process alone.

``REFLECTDEPTH_ALLOCATOR`` picks one (default ``tunables``); an already set ``GLIBC_TUNABLES``
or ``LD_PRELOAD`` is respected (the user has chosen). ``benchmarks/allocator.py`` measures
the choices side by side.

**NumPy's BLAS.** NumPy's OpenBLAS starts a thread per core for any sizeable product (the
SIFT descriptor matching of the reflection, ray products) and its threads then spin-wait,
taking a core from the networks and the SIFT worker that run at the same moment. Measured on
the 2-core box: ``estimate_plane_normal`` 250 → 160 ms of CPU a photo, a 48-frame clip
11.1 → 9.3 s, the same depths bit for bit. So the command line gives NumPy's OpenBLAS one
thread (:func:`single_threaded_numpy_blas`) unless ``OPENBLAS_NUM_THREADS`` or
``OMP_NUM_THREADS`` is set; code that imports the package sets the variable itself, before
NumPy is imported, if it wants the same.

**onnxruntime.** :class:`OnnxNetwork` runs one exported network; :func:`onnx_networks`
wraps sessions so they are called like the PyTorch networks (same inputs, same output
types), which is how :class:`reflectdepth.predictor.Predictor` runs ``runtime="onnx"``.
"""

from __future__ import annotations

import ctypes.util
import os
import sys
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from reflectdepth.errors import UserError

if TYPE_CHECKING:  # torch is imported lazily: the allocator re-exec runs before any import
    import torch

ALLOCATOR_ENV = "REFLECTDEPTH_ALLOCATOR"
#: Set in the re-executed process, so it happens at most once (also in its children).
REEXEC_MARK = "_REFLECTDEPTH_ALLOCATOR_APPLIED"
ALLOCATORS = ("tunables", "jemalloc", "tcmalloc", "system")
DEFAULT_ALLOCATOR = "tunables"
_OFF = ("system", "off", "0", "none", "glibc")
_MIB = 1024 * 1024
#: No mmap for large blocks; keep up to 4 GiB of freed heap; grow the heap 64 MiB at a time.
GLIBC_MALLOC_TUNABLES = (
    f"glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold={4096 * _MIB}"
    f":glibc.malloc.top_pad={64 * _MIB}"
)
_LIBRARIES = {"jemalloc": ("jemalloc",), "tcmalloc": ("tcmalloc", "tcmalloc_minimal")}
_LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
             "/usr/local/lib")  # fmt: skip


def find_allocator_library(name: str) -> str | None:
    """Absolute path of the jemalloc or tcmalloc shared library, or ``None`` when absent."""
    for stem in _LIBRARIES[name]:
        found = ctypes.util.find_library(stem)
        if found:
            if os.path.isabs(found):
                return found
            for folder in _LIB_DIRS:
                path = os.path.join(folder, found)
                if os.path.isfile(path):
                    return path
    return None


def _uses_glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (AttributeError, ValueError, OSError):
        return False


def allocator_env(
    mode: str | None = None,
    environ: Mapping[str, str] | None = None,
    find_library: Callable[[str], str | None] = find_allocator_library,
    glibc: bool | None = None,
) -> dict[str, str] | None:
    """The environment to re-execute with for allocator ``mode``, or ``None`` to run as is.

    Args:
        mode: one of :data:`ALLOCATORS` (``"off"`` = ``"system"``); ``None`` reads
            ``REFLECTDEPTH_ALLOCATOR`` from ``environ`` (default ``"tunables"``).
        environ: the current environment (default ``os.environ``); it is not modified.
        find_library: looks up ``"jemalloc"`` / ``"tcmalloc"`` (a path or ``None``).
        glibc: whether this process runs on glibc (default: detected).

    ``None`` is returned when the mode is ``system``, when this process was already
    re-executed, when the user set ``GLIBC_TUNABLES`` (tunables) or ``LD_PRELOAD`` (always
    respected), when the platform is not glibc (tunables), or when the library is missing —
    falling back to the tunables then. An unknown mode raises :class:`UserError`.
    """
    env = dict(os.environ if environ is None else environ)
    if mode is None:
        mode = env.get(ALLOCATOR_ENV, "").strip().lower() or DEFAULT_ALLOCATOR
    if mode in _OFF:
        return None
    if mode not in ALLOCATORS:
        raise UserError(
            f"{ALLOCATOR_ENV}={mode!r}: expected one of {', '.join(ALLOCATORS)} (or off)"
        )
    if env.get(REEXEC_MARK) or env.get("LD_PRELOAD"):
        return None
    if mode in _LIBRARIES:
        library = find_library(mode)
        if library is not None:
            env["LD_PRELOAD"] = library
            env[REEXEC_MARK] = mode
            return env
        mode = "tunables"  # the library is not installed here
    if glibc is None:
        glibc = _uses_glibc()
    if not glibc or env.get("GLIBC_TUNABLES"):
        return None
    env["GLIBC_TUNABLES"] = GLIBC_MALLOC_TUNABLES
    env[REEXEC_MARK] = mode
    return env


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
"""What OpenBLAS reads for its thread count (the first set one wins)."""


def single_threaded_numpy_blas(
    environ: MutableMapping[str, str] | None = None, modules: Mapping[str, Any] | None = None
) -> bool:
    """Set ``OPENBLAS_NUM_THREADS=1`` for NumPy's BLAS (module docstring), unless one of
    :data:`BLAS_THREAD_VARIABLES` is set already or NumPy is imported (OpenBLAS reads it when
    it loads). ``environ``/``modules`` default to ``os.environ``/``sys.modules``. Returns
    whether it set the variable."""
    env = os.environ if environ is None else environ
    loaded = sys.modules if modules is None else modules
    if "numpy" in loaded or any(env.get(name) for name in BLAS_THREAD_VARIABLES):
        return False
    env["OPENBLAS_NUM_THREADS"] = "1"
    return True


def maybe_reexec(
    argv: Sequence[str] | None = None,
    environ: MutableMapping[str, str] | None = None,
    execve: Callable[[str, list[str], dict[str, str]], Any] = os.execve,
) -> bool:
    """Re-execute this command line once with the allocator environment (module docstring).

    ``argv`` is the command line after the program name (default ``sys.argv[1:]``); the new
    process runs ``python -m reflectdepth ARGV``. Returns ``False`` when nothing needs doing
    (``execve`` does not return otherwise; a failing ``execve`` also returns ``False`` and
    the command runs in this process).
    """
    env = allocator_env(environ=os.environ if environ is None else environ)
    if env is None or not sys.executable:
        return False
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        execve(sys.executable, [sys.executable, "-m", "reflectdepth", *args], env)
    except OSError:
        return False
    return True


def allocator_state(environ: Mapping[str, str] | None = None) -> dict[str, str | None]:
    """What allocator set-up this process runs with (for benchmark records)."""
    env = os.environ if environ is None else environ
    return {
        "mode": env.get(REEXEC_MARK) or ("ld_preload" if env.get("LD_PRELOAD") else "system"),
        "GLIBC_TUNABLES": env.get("GLIBC_TUNABLES"),
        "LD_PRELOAD": env.get("LD_PRELOAD"),
    }


# --------------------------------------------------------------------------------------------
# onnxruntime


#: CPU feature flags (``/proc/cpuinfo``) of native bf16 matrix arithmetic: x86 AVX512-BF16 or
#: AMX, Arm's BF16 extension.
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """Feature flags of the first CPU in ``/proc/cpuinfo`` (x86 ``flags``, Arm ``Features``);
    empty where that file does not exist (macOS, Windows)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:
            return set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()


def native_bf16(device: torch.device | str = "cpu", cpuinfo: str | None = None) -> bool:
    """Whether bf16 autocast runs on native bf16 hardware on ``device``.

    CUDA: ``torch.cuda.is_bf16_supported()``. CPU: a flag of :data:`NATIVE_BF16_FLAGS` *and*
    oneDNN's bf16 support. oneDNN alone is not enough: it also reports bf16 on AVX-512 CPUs
    without BF16, where bf16 is emulated and can be slower than fp32.
    """
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu" or not cpu_flags(cpuinfo) & NATIVE_BF16_FLAGS:
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _import_ort() -> Any:
    try:
        import onnxruntime
    except ImportError:
        raise UserError(
            "the ONNX runtime needs the onnxruntime package (pip install onnx onnxruntime)"
        ) from None
    return onnxruntime


def ort_providers(device: torch.device | str = "cpu") -> list[str]:
    """onnxruntime execution providers for a device (``"cpu"``, ``"cuda"``, ``"cuda:1"`` or a
    torch device; CUDA when asked and available)."""
    ort = _import_ort()
    if str(device).split(":")[0] == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise UserError(
                "--runtime onnx --device cuda: this onnxruntime has no CUDA provider "
                "(install onnxruntime-gpu)"
            )
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def onnx_session(
    model: str | os.PathLike | bytes,
    device: str = "cpu",
    threads: int = 0,
    optimized: str | os.PathLike | None = None,
) -> Any:
    """An onnxruntime ``InferenceSession`` of ``model`` (a ``.onnx`` file or its bytes) set up
    as the predictor runs it: ``threads`` intra-op threads (0 = onnxruntime's choice), one
    inter-op thread, no spinning, all graph optimisations. Needs no torch. Raises
    :class:`UserError` when onnxruntime is missing or cannot load the model.

    ``optimized``: a file for the optimised graph. When it exists it is loaded instead (the
    optimisations are already in it: 0.55 → 0.2 s for the three networks here); else it is
    written for the next time (specific to this machine and onnxruntime version: name it
    so; a failure to write it is ignored)."""
    ort = _import_ort()
    options = ort.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    # Spinning worker threads would steal the cores from the torch ops that run between
    # two sessions in the pipeline (measured: 262 -> 49 ms per 256x128 predict).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    source = model if isinstance(model, bytes) else str(Path(model))
    tmp = None
    if optimized is not None and Path(optimized).is_file():
        source = str(optimized)
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    elif optimized is not None:
        tmp = Path(optimized).with_name(f".{Path(optimized).name}.{os.getpid()}.tmp")
        options.optimized_model_filepath = str(tmp)
        options.log_severity_level = 3  # not the "hardware specific" warning: we know
    try:
        session = ort.InferenceSession(
            source, sess_options=options, providers=ort_providers(device)
        )
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
        where = "ONNX model" if isinstance(model, bytes) else str(source)
        raise UserError(f"{where}: onnxruntime cannot load it: {exc}") from None
    if tmp is not None:
        try:
            os.replace(tmp, optimized)
        except OSError:
            tmp.unlink(missing_ok=True)
    return session


class OnnxNetwork:
    """One ONNX model in an onnxruntime session; tensors in, tensors out.

    Args:
        model: a ``.onnx`` file or the serialised model bytes.
        device: where outputs are returned (and the execution provider).
        threads: intra-op threads (default: ``torch.get_num_threads()``, so torch and
            onnxruntime compare on equal terms).
    """

    def __init__(
        self, model: str | os.PathLike | bytes, device: torch.device | str = "cpu",
        threads: int | None = None,
    ) -> None:  # fmt: skip
        import torch

        threads = threads or torch.get_num_threads()
        self.session = onnx_session(model, str(torch.device(device)), threads)
        self.device = torch.device(device)
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, **inputs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Run on named ``(B, C, H, W)`` float32 tensors; returns the named outputs."""
        import torch

        feed = {
            name: inputs[name].detach().float().contiguous().cpu().numpy()
            for name in self.input_names
        }
        outs = self.session.run(self.output_names, feed)
        return {
            name: torch.from_numpy(out).to(self.device)
            for name, out in zip(self.output_names, outs, strict=True)
        }


class _OnnxModule:
    """Base of the wrappers: the torch network's ``config`` and attributes, ONNX forward."""

    def __init__(self, session: OnnxNetwork, net: torch.nn.Module) -> None:
        self.session = session
        self.config = dict(getattr(net, "config", {}))

    def eval(self) -> _OnnxModule:
        return self


class OnnxSegmentationNet(_OnnxModule):
    """``image -> SegmentationOutput(prob, logits)`` like :class:`SegmentationNet`."""

    def __call__(self, image: torch.Tensor) -> Any:
        from reflectdepth.networks import SegmentationOutput

        out = self.session(image=image)
        return SegmentationOutput(out["prob"], out["logits"])


class OnnxDepthNet(_OnnxModule):
    """``(image, water_mask) -> DepthOutput`` (one scale) like :class:`DepthNet`."""

    def __init__(self, session: OnnxNetwork, net: torch.nn.Module) -> None:
        super().__init__(session, net)
        self.min_depth, self.max_depth = net.min_depth, net.max_depth
        self.input_mode = net.input_mode

    def __call__(self, image: torch.Tensor, water_mask: torch.Tensor | None = None) -> Any:
        from reflectdepth.networks import DepthOutput

        if water_mask is None:
            water_mask = image.new_zeros(image.shape[0], 1, *image.shape[2:])
        out = self.session(image=image, mask=water_mask)
        return DepthOutput(out["depth"], out["disp"], [out["depth"]], [out["disp"]])


class OnnxPoseNet(_OnnxModule):
    """``(real, virtual) -> {"R", "t", "normal", "distance"}`` like :class:`PoseNet`."""

    def __call__(self, real: torch.Tensor, virtual: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.session(real=real, virtual=virtual)


_WRAPPERS = {"segmentation": OnnxSegmentationNet, "depth": OnnxDepthNet, "pose": OnnxPoseNet}


def onnx_networks(
    networks: Mapping[str, torch.nn.Module],
    models: Mapping[str, str | os.PathLike | bytes],
    device: torch.device | str = "cpu",
) -> dict[str, Any]:
    """onnxruntime stand-ins for ``networks`` (name → torch module) from exported ``models``
    (name → ``.onnx`` file or bytes, as written by :mod:`reflectdepth.export`)."""
    return {
        name: _WRAPPERS[name](OnnxNetwork(models[name], device), net)
        for name, net in networks.items()
        if net is not None
    }
