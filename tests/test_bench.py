"""bench: FLOP counting against the analytic count, the tiny end-to-end run and its JSON,
memory tracking, presets against the YAML configs, and the allocator re-exec logic."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from reflectdepth import bench, cli, runtime
from reflectdepth.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")


def test_flops_of_one_conv_equal_the_analytic_count():
    b, c_in, c_out, k, h, w = 2, 3, 8, 3, 16, 20
    conv = torch.nn.Conv2d(c_in, c_out, k, padding=1, bias=False)
    x = torch.rand(b, c_in, h, w)
    with torch.no_grad():
        flops = bench.count_flops(lambda: conv(x))
    assert flops == 2 * b * c_out * h * w * c_in * k * k  # one multiply-add = 2 FLOPs


def test_flops_of_a_strided_conv_and_a_matmul():
    conv = torch.nn.Conv2d(4, 6, 3, stride=2, padding=1)
    x = torch.rand(1, 4, 10, 14)
    with torch.no_grad():
        assert bench.count_flops(lambda: conv(x)) == 2 * 6 * 5 * 7 * 4 * 9
    a, b = torch.rand(7, 5), torch.rand(5, 3)
    assert bench.count_flops(lambda: a @ b) == 2 * 7 * 5 * 3


def test_tensor_memory_tracker_counts_live_storages():
    tracker = bench.TensorMemoryTracker()
    with tracker:
        a = torch.ones(1000, 250)  # 1e6 bytes
        b = a * 2.0  # another 1e6
        del a
        c = b + 1.0  # a's storage is freed: at most 2e6 live at once
        del b, c
    assert tracker.peak == 2_000_000
    assert tracker.live == 0


def test_bench_command_tiny_run_writes_every_stage(tmp_path, capsys):
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump({"width": 4, "size": [64, 32], "pose": "mirror"}))
    out = tmp_path / "bench.json"
    argv = ["bench", "--config", str(config), "--json", str(out), "--repeats", "2",
            "--warmup", "1", "--levers", "eager_fp32,inference_mode",
            "--predict-batch", "2"]  # fmt: skip
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert set(result["stages"]) == {*bench.STAGES, "predict_batched"}
    assert result["spec"]["size"] == [64, 32] and result["spec"]["depth_width"] == 4
    assert result["matmul"]["fp32"]["gflops"] > 0
    nets = bench.build_networks(bench.resolve_spec(config))
    for stage, entry in result["stages"].items():
        assert stage in printed
        assert entry["flops"] > 0, stage
        for lever, r in entry["levers"].items():
            assert 0 < r["min_s"] <= r["median_s"], (stage, lever)
            assert len(r["times_s"]) == 2
            assert r["gflops_per_s"] > 0 and r["fraction_of_peak"] > 0
            assert r["peak_tensor_bytes"] >= 0
        if stage in bench.NETWORK_STAGES:
            assert entry["params"] == sum(p.numel() for p in nets[stage].parameters())
            assert set(entry["levers"]) == {"eager_fp32", "inference_mode"}
    # The U-Net's count is the sum over its convolutions of 2 * C_in * k * k per output value.
    analytic = []

    def conv_flops(module, inputs, output):
        k = module.kernel_size[0] * module.kernel_size[1]
        analytic.append(2 * output.numel() * module.in_channels // module.groups * k)

    for m in nets["segmentation"].modules():
        if isinstance(m, torch.nn.Conv2d):
            m.register_forward_hook(conv_flops)
    with torch.no_grad():
        nets["segmentation"](torch.rand(1, 3, 32, 64))
    assert result["stages"]["segmentation"]["flops"] == sum(analytic)
    batched = result["stages"]["predict_batched"]
    assert batched["batch"] == 2
    assert batched["flops"] == pytest.approx(2 * result["stages"]["predict"]["flops"], rel=1e-6)
    assert result["stages"]["train_step"]["flops"] > 2 * result["stages"]["depth"]["flops"]


def test_presets_mirror_the_yaml_configs():
    for name, seg_name in (("cpu", "seg_cpu"), ("paper", "seg_paper")):
        depth = yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text())
        seg = yaml.safe_load((ROOT / "configs" / f"{seg_name}.yaml").read_text())
        spec = bench.PRESETS[name]
        assert list(spec.size) == depth["size"] == seg["size"]
        assert spec.depth_width == depth["width"] and spec.seg_width == seg["width"]
        assert spec.pose == depth["pose"]
        assert spec.loss == depth["loss"] and spec.kernel == depth["kernel"]


def test_cli_help_lists_match_the_bench_module():
    assert cli.BENCH_STAGES == bench.STAGES
    assert cli.BENCH_LEVERS == bench.DEFAULT_LEVERS
    assert set(cli.BENCH_LEVERS + cli.BENCH_EXTRA_LEVERS) == set(bench.LEVERS)


def test_resolve_spec_overrides_and_errors():
    spec = bench.resolve_spec("paper", (512, 256), train_batch=2)
    assert spec.size == (512, 256) and spec.depth_width == 64 and spec.train_batch == 2
    with pytest.raises(UserError, match="at least 32x32"):
        bench.resolve_spec("cpu", (16, 64))
    with pytest.raises(UserError, match="train-batch"):
        bench.resolve_spec("cpu", None, train_batch=0)
    with pytest.raises(UserError, match="config file not found"):
        bench.resolve_spec("no/such.yaml")
    spec = bench.resolve_spec("cpu", (64, 32))
    with pytest.raises(UserError, match="unknown lever"):
        bench.run_bench(spec, levers=["warp_speed"], stages=["plane"], repeats=1)
    with pytest.raises(UserError, match="unknown stage"):
        bench.run_bench(spec, stages=["everything"], repeats=1)


def test_matmul_rate_is_positive():
    rate = bench.matmul_rate(torch.float32, n=128, min_time=0.0)
    assert rate["gflops"] > 0 and rate["n"] == 128


# ------------------------------------------------------------------------- allocator set-up


def _env(**extra):
    return {"PATH": "/usr/bin", **extra}


def test_allocator_default_sets_glibc_tunables():
    env = runtime.allocator_env(environ=_env(), glibc=True)
    assert env["GLIBC_TUNABLES"] == runtime.GLIBC_MALLOC_TUNABLES
    assert "glibc.malloc.mmap_max=0" in env["GLIBC_TUNABLES"]
    assert env[runtime.REEXEC_MARK] == "tunables"
    assert env["PATH"] == "/usr/bin"


@pytest.mark.parametrize("value", ["system", "off", "OFF", "0"])
def test_allocator_opt_out(value):
    assert runtime.allocator_env(environ=_env(REFLECTDEPTH_ALLOCATOR=value), glibc=True) is None


def test_allocator_respects_the_user_and_runs_once():
    assert (
        runtime.allocator_env(environ=_env(GLIBC_TUNABLES="glibc.malloc.x=1"), glibc=True) is None
    )
    assert runtime.allocator_env(environ=_env(LD_PRELOAD="/lib/x.so"), glibc=True) is None
    marked = _env(**{runtime.REEXEC_MARK: "tunables"})
    assert runtime.allocator_env(environ=marked, glibc=True) is None
    assert runtime.allocator_env(environ=_env(), glibc=False) is None  # musl, macOS, Windows


def test_allocator_preload_library_or_fallback():
    env = runtime.allocator_env(
        environ=_env(REFLECTDEPTH_ALLOCATOR="jemalloc"), find_library=lambda n: f"/x/lib{n}.so",
        glibc=True,
    )  # fmt: skip
    assert env["LD_PRELOAD"] == "/x/libjemalloc.so" and "GLIBC_TUNABLES" not in env
    env = runtime.allocator_env(
        environ=_env(REFLECTDEPTH_ALLOCATOR="tcmalloc"), find_library=lambda n: None, glibc=True
    )
    assert env["GLIBC_TUNABLES"] == runtime.GLIBC_MALLOC_TUNABLES and "LD_PRELOAD" not in env
    with pytest.raises(UserError, match="REFLECTDEPTH_ALLOCATOR"):
        runtime.allocator_env(environ=_env(REFLECTDEPTH_ALLOCATOR="fastest"))


def test_maybe_reexec_runs_python_m_reflectdepth_once(monkeypatch):
    monkeypatch.setattr(runtime, "_uses_glibc", lambda: True)
    calls = []
    done = runtime.maybe_reexec(["predict", "x.png"], _env(), lambda *a: calls.append(a))
    assert done
    exe, args, env = calls[0]
    assert exe == sys.executable and args == [sys.executable, "-m", "reflectdepth", "predict",
                                              "x.png"]  # fmt: skip
    assert env[runtime.REEXEC_MARK] == "tunables"
    assert not runtime.maybe_reexec(["predict"], env, lambda *a: calls.append(a))
    assert len(calls) == 1

    def fail(*args):
        raise OSError("exec failed")

    assert not runtime.maybe_reexec(["predict"], _env(), fail)  # runs on in this process


def test_cli_main_with_argv_never_reexecs(monkeypatch, capsys):
    monkeypatch.setattr(runtime, "maybe_reexec", lambda *a, **k: pytest.fail("re-exec"))
    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert "reflectdepth" in capsys.readouterr().out


def test_reexec_applies_the_tunables_in_a_real_process():
    code = (
        "import os, sys; from reflectdepth import runtime; "
        "runtime.maybe_reexec([], execve=lambda exe, args, env: os.execve(exe, [exe, '-c', "
        '\'import os; print(os.environ.get("GLIBC_TUNABLES")); '
        "print(os.environ.get(\"_REFLECTDEPTH_ALLOCATOR_APPLIED\"))'], env)); print('no exec')"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "LD_PRELOAD")}
    env.pop(runtime.REEXEC_MARK, None)
    env.pop(runtime.ALLOCATOR_ENV, None)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    if runtime._uses_glibc():
        assert proc.stdout.split("\n")[:2] == [runtime.GLIBC_MALLOC_TUNABLES, "tunables"]
    else:
        assert proc.stdout.strip() == "no exec"


# ------------------------------------------------------------------- precision="auto" set-up

X86_PLAIN = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512vl\n"
X86_BF16 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_bf16 amx_bf16\n"
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


def test_cpu_flags_parse_x86_and_arm_cpuinfo():
    assert "avx512_bf16" in runtime.cpu_flags(X86_BF16)
    assert "bf16" in runtime.cpu_flags(ARM_BF16)
    assert runtime.cpu_flags("model name : something\n") == set()


def test_native_bf16_needs_the_cpu_flag_not_only_onednn():
    # AVX-512 without BF16: oneDNN would emulate bf16 (slower), so "auto" must stay fp32
    assert not runtime.native_bf16("cpu", cpuinfo=X86_PLAIN)
    onednn = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert runtime.native_bf16("cpu", cpuinfo=X86_BF16) == onednn
    assert not runtime.native_bf16("meta")


def test_auto_precision_resolves_per_device_and_runtime():
    from reflectdepth.pipeline import resolve_precision

    expected = "bf16" if runtime.native_bf16("cpu") else "fp32"
    assert resolve_precision("auto", "cpu") == expected
    assert resolve_precision("auto", "cpu", runtime="onnx") == "fp32"  # onnx runs fp32 graphs
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu", runtime="onnx") == "bf16"  # explicit: passed through


def test_numpy_blas_gets_one_thread_unless_the_user_chose():
    env = _env()
    assert (
        runtime.single_threaded_numpy_blas(env, modules={}) and env["OPENBLAS_NUM_THREADS"] == "1"
    )
    for name in runtime.BLAS_THREAD_VARIABLES:  # the user's choice stands
        env = _env(**{name: "2"})
        assert not runtime.single_threaded_numpy_blas(env, modules={})
        assert env.get("OPENBLAS_NUM_THREADS", "2") == "2"
    env = _env()  # too late once NumPy (and its OpenBLAS) is loaded
    assert not runtime.single_threaded_numpy_blas(env, modules={"numpy": object()})
    assert "OPENBLAS_NUM_THREADS" not in env


def test_the_command_line_sets_numpy_blas_before_numpy_loads():
    code = (
        "import os, sys\n"
        "sys.argv = ['reflectdepth', '--version']\n"
        "from reflectdepth.cli import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "assert 'numpy' not in sys.modules\n"
        "assert os.environ.get('OPENBLAS_NUM_THREADS') == '1'\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in runtime.BLAS_THREAD_VARIABLES}
    env["REFLECTDEPTH_ALLOCATOR"] = "off"
    subprocess.run([sys.executable, "-c", code], check=True, env=env, capture_output=True)
