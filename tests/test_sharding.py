"""The sweep's batch axis sharded over 4 virtual CPU devices gives the rows of the single-device
run (issue 7, scaling out).

XLA_FLAGS must be set before jax is imported, so the sharded run is a subprocess
(``python -m nmpc_jax.sweep`` with --xla_force_host_platform_device_count=4); it is started
first and compiles while this process runs the same chunk on its one device.
"""

import json
import os
import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest

from nmpc_jax.sweep import config as config_lib
from nmpc_jax.sweep import compare, runner

ROOT = pathlib.Path(__file__).resolve().parent.parent
PUSH_64 = ROOT / "configs" / "push_64.toml"
DEVICES = 4


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("sharding")
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={DEVICES}",
               JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    sharded = subprocess.Popen(
        [sys.executable, "-m", "nmpc_jax.sweep", str(PUSH_64), "--out", str(base / "sharded"),
         "--max-chunks", "1", "--no-progress"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cfg = config_lib.load(PUSH_64)
    assert len(jax.local_devices()) == 1
    single = runner.run_sweep(cfg, base / "single", max_chunks=1, progress=False)
    out, err = sharded.communicate(timeout=900)
    assert sharded.returncode == 0, err[-3000:]
    return cfg, base, single, out


# Slow (about 3 min of a 2-core CI machine: the subprocess compiles the 4-device MJX program and
# runs 64 trials on 4 virtual devices); the default run keeps the sharding mechanism's own test
# below (the custom calls run per device, identical results on 4 devices).
@pytest.mark.slow
def test_sharded_run_used_four_devices(runs):
    _, base, _, _ = runs
    manifest = json.loads((base / "sharded" / "manifest.json").read_text())
    assert len(manifest["devices"]) == DEVICES
    assert manifest["finished"] == [0]


@pytest.mark.slow
def test_sharded_rows_equal_single_device_rows(runs):
    cfg, base, _, _ = runs
    one = runner.read_rows(base / "single")
    four = runner.read_rows(base / "sharded")
    assert list(one) == list(four)
    assert len(one["trial"]) == cfg.chunk_size
    for k in one:
        if one[k].dtype == object:
            np.testing.assert_array_equal(one[k], four[k], err_msg=k)
        else:
            np.testing.assert_allclose(four[k], one[k], rtol=1e-9, atol=1e-12, err_msg=k)


@pytest.mark.slow
def test_compare_reports_the_sharded_run_identical(runs):
    cfg, base, _, _ = runs
    result = compare.compare(base / "single", base / "sharded")
    compare.print_report(result)
    # equal to the tolerance of the test above (not bit for bit: 4 devices run another program)
    assert result["trials_compared"] == result["close_trials"] == cfg.chunk_size
    assert result["survived_disagreements"] == 0
    assert result["timing"]["base"]["devices"] == 1
    assert result["timing"]["other"]["devices"] == DEVICES
    assert result["device_ratio"] == DEVICES


_NO_GATHER_SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, "tests")
from nmpc_jax.qp import IPMOptions, solve_qp
from nmpc_jax.sweep import runner
from references import casadi_qp as cq
qp = cq.random_qp(np.random.default_rng(0), 5, 4, 2, 4, active=True)
batch = jax.tree.map(lambda a: jnp.stack([a * (1 + 0.01 * i) for i in range(8)]), qp)
solve = jax.vmap(lambda q, scale: scale * solve_qp(q, options=IPMOptions()).iterate.u,
                 in_axes=(0, None))
program = runner.sharded_program(solve, runner.trial_mesh(), 2, replicated=(1,))
text = program.lower(batch, 2.0).compile().as_text()
print(json.dumps({"devices": len(jax.devices()), "all_gathers": text.count("all-gather"),
                  "native_calls": text.count("nmpc_ocp_ipm"),
                  "sharded": np.asarray(program(batch, 2.0)).tolist(),
                  "single": np.asarray(jax.jit(solve)(batch, 2.0)).tolist()}))
"""


def test_sharded_program_runs_custom_calls_per_device():
    """runner.sharded_program on 4 virtual devices: the native IPM's ffi_call runs on each
    device's shard (no all-gather of the batch, which jit's automatic partitioning inserts
    around custom calls) and gives the single-device results."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={DEVICES}",
               JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", _NO_GATHER_SCRIPT], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == DEVICES
    assert out["native_calls"] >= 1 and out["all_gathers"] == 0
    np.testing.assert_allclose(out["sharded"], out["single"], rtol=0, atol=1e-12)
