import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache per test session (also for the subprocesses and notebook
# kernels that tests start, through the environment): identical programs compiled by several
# tests (the MJX closed loop of the sweep, sharding and notebook tests) compile once.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import tempfile  # noqa: E402

    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="nmpc-jax-cache-")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (``-n 2 --dist loadgroup``, the README's test command) the tests of one
    module run on one worker, so its module-scoped compiled programs compile once; the notebook
    tests (independent kernels) are spread over the workers."""
    import pytest

    for item in items:
        module = item.module.__name__ if item.module is not None else item.nodeid
        name = module.rsplit(".", 1)[-1]
        if name not in SPREAD_MODULES:
            item.add_marker(pytest.mark.xdist_group(SHARED_GROUPS.get(name, name)))


SPREAD_MODULES = {"test_notebooks"}
# Modules that run one compiled program between them go to one worker, where the second finds
# it in the process (``sweep.runner``'s cache of compiled chunks): test_sharding's one-device
# run is test_sweep's push_64 chunk.
SHARED_GROUPS = {"test_sharding": "test_sweep"}
