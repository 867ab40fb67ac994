"""Precision that follows the hardware, and the hardware block every run records."""

import json
import warnings

import pytest
import torch

from nerfslam import hardware

AVX2_EPYC = {"model name": "AMD EPYC 7B13", "flags": "fpu sse sse2 avx avx2 fma bmi2"}
SAPPHIRE_RAPIDS = {"model name": "Intel(R) Xeon(R) Platinum 8481C", "flags": "avx2 fma avx512f avx512_bf16 amx_bf16"}


@pytest.fixture
def cpu(monkeypatch):
    def pretend(info):
        monkeypatch.setattr(hardware, "_cpuinfo", lambda: info)
        hardware._warn_emulated_bf16.cache_clear()
    yield pretend
    hardware._warn_emulated_bf16.cache_clear()


def test_auto_is_float32_on_a_cpu_without_native_bf16_and_forced_bf16_warns_once(cpu):
    cpu(AVX2_EPYC)
    assert not hardware.native_bf16("cpu")
    assert hardware.mlp_precision("auto", "cpu") == "float32"
    assert hardware.mlp_precision("float32", "cpu") == "float32"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert hardware.mlp_precision("bfloat16", "cpu") == "bfloat16"
        assert hardware.mlp_precision("bfloat16", "cpu") == "bfloat16"
    [warning] = caught
    assert "AMD EPYC 7B13" in str(warning.message) and "12x slower" in str(warning.message)


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(), reason="oneDNN has no bf16 kernels here")
def test_auto_is_bfloat16_on_native_bf16_units(cpu):
    cpu(SAPPHIRE_RAPIDS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert hardware.mlp_precision("auto", "cpu") == "bfloat16"
        assert hardware.mlp_precision("bfloat16", "cpu") == "bfloat16"


def test_nerf_mapper_resolves_auto_before_building_its_field(cpu):
    from nerfslam.mapping.nerf.mapper import NeRFMapper, NeRFMapperConfig

    cpu(AVX2_EPYC)
    mapper = NeRFMapper(NeRFMapperConfig(log2_table_size=12, max_resolution=64), bounds=[[0, 0, 0], [1, 1, 1]])
    assert mapper.mlp_precision == "float32"
    assert mapper.field.density_mlp.dtype == torch.float32


def test_results_json_records_the_hardware(tmp_path):
    import toy_components
    from nerfslam.config import load_experiment
    from nerfslam.engine.run import run
    from nerfslam.mapping.nerf import hashgrid_fused

    path = toy_components.write_toy_experiment(tmp_path / "e.yaml", "hw", dataset={"frames": 6}, trainer={"max_steps": 3})
    results = json.loads((run(load_experiment(path).runs[0], tmp_path / "r") / "results.json").read_text())
    block = results["hardware"]
    assert block["cpu"] == hardware.cpu_model() and block["threads"] == torch.get_num_threads()
    assert block["hashgrid_simd"] == hashgrid_fused.simd_path() and block["mlp_precision"] is None
