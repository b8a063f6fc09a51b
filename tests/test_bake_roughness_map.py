"""Known-answer tests for the Ward -> Principled mapping."""
from __future__ import annotations

import numpy as np
import pytest

from appfusion.core.bake import roughness_map as rm


def test_lobes_are_normalised():
    # Ward's albedo at normal view ≈ 1 for small α; GGX's D integrates cos θh to 1.
    assert rm.ward_albedo(0.05)[-1] == pytest.approx(0.98, abs=0.02)
    th = np.linspace(0, np.pi / 2, 20001)[:-1]
    a2 = 0.2 ** 2
    d = a2 / (np.pi * np.cos(th) ** 4 * (a2 + np.tan(th) ** 2) ** 2)
    assert np.trapz(d * np.cos(th) * np.sin(th) * 2 * np.pi, th) == pytest.approx(1.0, abs=1e-3)


def test_fresnel_known_values():
    assert rm.fresnel_dielectric(np.array(1.0), 0.04) == pytest.approx(0.04, abs=1e-6)
    assert rm.fresnel_dielectric(np.array(1e-6), 0.04) == pytest.approx(1.0, abs=1e-3)
    # n = 1.5 at 60°: Rs = 0.1766, Rp = 0.0018 -> 0.0892
    assert rm.fresnel_dielectric(np.array(0.5), 0.04) == pytest.approx(0.0892, abs=5e-4)


def test_stored_table_matches_a_fresh_fit():
    t = rm.fit_table()
    for i, j in ((2, 4), (8, 2), (12, 6)):
        r, res = rm._fit_one(rm.ALPHA_GRID[i], rm.RHO_S_GRID[j])
        assert t["roughness"][i, j] == pytest.approx(r, abs=1e-5)
        assert t["residual"][i, j] == pytest.approx(res, abs=1e-5)


def test_ward_to_principled():
    p = rm.ward_to_principled(np.array([0.02, 0.1, 0.3]),
                              np.array([[0.05, 0.05, 0.05], [0.2, 0.1, 0.0], [0.0, 0.0, 0.0]]))
    # Roughness near sqrt(α) (notes §4.2), within the fit's few percent.
    np.testing.assert_allclose(p.roughness[:2], np.sqrt([0.02, 0.1]), rtol=0.05)
    # F0 = max channel of ρs; Level 0.5 <-> F0 0.04 at IOR 1.5.
    np.testing.assert_allclose(p.f0, [0.05, 0.2, 0.0])
    np.testing.assert_allclose(p.specular_ior_level, [0.625, 2.5, 0.0])
    np.testing.assert_allclose(p.specular_tint, [[1, 1, 1], [1, 0.5, 0], [1, 1, 1]])
    assert p.ior == 1.5
    # Table lookups reproduce grid points.
    q = rm.ward_to_principled(rm.ALPHA_GRID[5], np.full(3, rm.RHO_S_GRID[3]))
    assert float(q.roughness) == pytest.approx(rm.fit_table()["roughness"][5, 3])
    with pytest.raises(ValueError, match="rho_s"):
        rm.ward_to_principled(0.1, [0.1, 0.1])
