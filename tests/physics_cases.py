"""Shared inputs of the physics comparison tests (tests/test_physics_fused.py, test_physics_kernel.py)."""
import torch

from monoforce.geometry import GridSpec


def bumpy(B, S, dtype, seed=0, amplitude=0.05):
    """Bumpy height plus random stiffness, damping and friction maps ``[B, S, S]`` at 0.1 m (seeded)."""
    g = torch.Generator().manual_seed(seed)
    X, Y = GridSpec(0.1, S).meshgrid(dtype=dtype)
    ph = torch.rand(B, 1, 1, generator=g, dtype=dtype) * 6.0
    height = amplitude * torch.sin(2.0 * X + ph) * torch.cos(1.7 * Y) + 0.02 * torch.rand(B, S, S, generator=g,
                                                                                           dtype=dtype)
    stiff = 2000.0 + 1000.0 * torch.rand(B, S, S, generator=g, dtype=dtype)
    damp = 30.0 + 20.0 * torch.rand(B, S, S, generator=g, dtype=dtype)
    fric = 0.5 + 0.4 * torch.rand(B, S, S, generator=g, dtype=dtype)
    return [height, stiff, damp, fric]


def assert_gradients_close(names, ref, got, rtol):
    """Each gradient pair nonzero (the loss really depends on it) and within ``rtol`` of the reference's max."""
    for name, a, b in zip(names, ref, got):
        assert a is not None and b is not None, name
        scale = float(a.abs().max())
        assert scale > 0, name
        err = float((a - b).abs().max())
        assert err <= rtol * scale, f"{name}: max |diff| {err:.3g} vs max |grad| {scale:.3g}"
