"""What the estimator's import costs the daemon's start-up, and that nothing is lost by it:
filterpy's EKF is loaded without the rest of filterpy, ``scipy.stats`` and ``scipy.special``
stay unloaded, and the chi-square gate equals SciPy's quantile."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.special import chdtri

from racbotd.estimation.gating import chi_square_survival, chi_square_threshold

PROBE = """
import json, sys
import racbotd.estimation.ekf as ekf
unloaded = ["scipy.stats", "scipy.special", "scipy.ndimage", "filterpy.discrete_bayes",
            "filterpy.kalman.UKF", "filterpy.kalman.kalman_filter"]
loaded_before = [name for name in unloaded if name in sys.modules]
import filterpy.kalman
import filterpy.stats
same_class = filterpy.kalman.ExtendedKalmanFilter is ekf.ExtendedKalmanFilter
everything = hasattr(filterpy.kalman, "UnscentedKalmanFilter")
norm_cdf = float(filterpy.stats.stats.norm.cdf(0.0))  # a proxy of the deferral, resolved now
import scipy.stats
real_stats = hasattr(scipy.stats, "chi2")
print(json.dumps([loaded_before, same_class, everything, norm_cdf, real_stats]))
"""


@pytest.mark.slow
def test_the_estimator_loads_filterpys_ekf_alone_and_filterpy_stays_whole_for_later_imports():
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True
    )
    loaded_before, same_class, everything, norm_cdf, real_stats = json.loads(out.stdout)
    assert loaded_before == []
    assert same_class and everything  # a later `import filterpy` gets all of it, same class
    assert norm_cdf == 0.5 and real_stats


@given(
    probability=st.floats(min_value=0.5, max_value=1.0 - 1e-12, exclude_min=True),
    dof=st.integers(min_value=1, max_value=12),
)
def test_the_chi_square_gate_is_scipys_quantile(probability: float, dof: int) -> None:
    expected = float(chdtri(dof, 1.0 - probability))
    threshold = chi_square_threshold(probability, dof)
    assert abs(threshold - expected) <= 1e-12 * expected
    assert abs(chi_square_survival(threshold, dof) - (1.0 - probability)) <= 1e-12


@pytest.mark.parametrize(("probability", "dof"), [(1.0, 3), (0.0, 3), (0.9, 0)])
def test_the_gate_refuses_what_has_no_quantile(probability: float, dof: int) -> None:
    with pytest.raises(ValueError, match="need 0 < probability < 1 and dof >= 1"):
        chi_square_threshold(probability, dof)


def test_the_default_gate() -> None:
    assert abs(chi_square_threshold(0.999) - 16.266236196238) < 1e-9  # 3 dof, d^2 < 16.27
