"""tagdock.stats, the runtime's chi-square and normal quantiles, against scipy's."""

import pytest
from scipy.stats import chi2, norm

from tagdock.stats import chi2_isf, chi2_sf, normal_isf


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 6, 9, 12])
def test_chi2_quantiles_are_scipys(dof):
    for p in (0.5, 0.05, 1e-3, 1e-5, 1e-7, 1e-9):
        assert chi2_isf(p, dof) == pytest.approx(chi2.isf(p, dof), rel=1e-10)
        x = chi2.isf(p, dof)
        assert chi2_sf(x, dof) == pytest.approx(p, rel=1e-10)
    assert chi2_sf(0.0, dof) == 1.0


def test_normal_quantiles_are_scipys():
    for p in (0.5, 0.1, 1e-3, 5e-8, 1e-9):
        assert normal_isf(p) == pytest.approx(norm.isf(p), rel=1e-12)


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, float("nan")])
def test_a_probability_outside_zero_one_is_refused(bad):
    with pytest.raises(ValueError, match="probability"):
        chi2_isf(bad, 2)
    with pytest.raises(ValueError, match="probability"):
        normal_isf(bad)
    with pytest.raises(ValueError, match="degrees of freedom"):
        chi2_sf(1.0, 0)
