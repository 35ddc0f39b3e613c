"""Shared test settings."""
import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # The tests' tensors are small: threads gain nothing, and on a shared, oversubscribed machine
    # OpenMP barriers make 2 threads many times slower than 1 (docs/encoder.md, BENCHMARKS.md).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(params=["kernel", "torch"])
def physics_backend(request, monkeypatch):
    """Run a test once with each implementation of ``method="euler"``: ``mf.simulate`` (and the engine's
    own calls) default to ``backend="auto"`` (the C kernel wherever it supports the call) or
    ``backend="torch"``, unless the test passes one. Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("physics_backend")``."""
    import monoforce as mf
    from monoforce.physics import engine

    if request.param == "kernel":
        from monoforce.physics import kernel

        if not kernel.available():
            pytest.skip(f"rollout kernel unavailable: {kernel.unavailable_reason()}")
    orig = engine.simulate

    def simulate(*args, **kwargs):
        kwargs.setdefault("backend", "auto" if request.param == "kernel" else "torch")
        return orig(*args, **kwargs)

    monkeypatch.setattr(mf, "simulate", simulate)
    monkeypatch.setattr(engine, "simulate", simulate)
    return request.param
