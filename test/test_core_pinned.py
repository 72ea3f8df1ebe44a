"""The plane's numbers: every task and algorithm, both engines, to the last bits a CPU allows.

Seed 3's noiseless costs after updates 1, 4 and the last of a 40-rollout run.  The arithmetic of
D = 2 (the per-step laws, the schedules' sums, the projection, the draws, the learners' updates,
the tasks' costs) is fixed by these floats to a relative 1e-11.  Not to ``==``: numpy and the
BLAS and LAPACK under it pick their kernels by the CPU's features, and the last bits differ
between CPU models (an AMD EPYC with AVX2 gives these floats to within 4e-14).  On one
machine every run is bit for bit the same, in-process and through the graph (the graph tests
compare with ``np.array_equal``), and a change to what is computed moves these figures far
more than 1e-11.
"""

import numpy as np
import pytest

from cpi2_ros.core import engine
from cpi2_ros.core.experiment import Session
from cpi2_ros.core.settings import load_settings

pytestmark = pytest.mark.slow  # 40-rollout sessions of every task, algorithm and engine

CASES = {
    "via-points": ("via-points", {}),
    "via-gains": ("via-gains", {}),
    "via-points-boolean": ("via-points-boolean", {}),
    "coupling": ("coupling", {}),
    "coupling-ridge": (
        "coupling",
        {"plant": {"field": {"divergence": 300.0, "push": [0.5, 4.0]}}},
    ),
    "via-points-diagonal": ("via-points", {"policy": {"stiffness_structure": "diagonal"}}),
    "via-points-fixed": ("via-points", {"policy": {"stiffness_structure": "fixed"}}),
    "via-points-pi2-options": (
        "via-points",
        {"policy": {"dmp_feedforward": True, "dmp_damping": "critical", "dmp_nu_end": 0.05}},
    ),
}
PINNED = {
    'via-points/cpi2': [1363036906.4468248, 929334442.4903276, 534781805.97330874],
    'via-points/pi2': [2198464265.4935417, 1797207163.2715433, 1504705030.2197523],
    'via-points/power': [1346690069.3579366, 1323881549.7626681, 684377890.6546406],
    'via-gains/cpi2': [2323668531.1889653, 2008045059.6360016, 1765021425.3936841],
    'via-gains/power': [2667481055.461479, 2565594640.343178, 1741349202.0594535],
    'via-points-boolean/cpi2': [460000000000.0, 370000000000.0, 290000000000.0],
    'coupling/cpi2': [1148888.0267855108, 882598.5677457267, 628868.8609333248],
    'coupling/pi2': [725674.5440951717, 725407.4803143449, 387578.3633712073],
    'coupling/power': [1667782.7741925544, 1588273.740767133, 814471.715361615],
    'coupling-ridge/cpi2': [6388699.400033691, 908850.1732442921, 958610.553405043],
    'coupling-ridge/power': [8904687.439441722, 9177273.384762108, 1072888.589456291],
    'via-points-diagonal/cpi2': [1333143563.6234004, 1082716054.6133301, 654540206.3908472],
    'via-points-diagonal/power': [1495180524.5366716, 1457460917.5931222, 933713427.6687915],
    'via-points-fixed/cpi2': [1350767918.7371109, 1079143877.6698377, 612537500.6366761],
    'via-points-fixed/pi2': [2175112252.184973, 1804554704.2914116, 1493540744.1416025],
    'via-points-pi2-options/pi2': [1513475389.3050666, 1235318730.209106, 1066722815.1270934],
}
RTOL = 1e-11  # across CPU models; see the module docstring
ENGINES = ["numpy"] + (["numba"] if engine.numba_available() else [])


@pytest.mark.parametrize("engine_name", ENGINES)
@pytest.mark.parametrize("case", sorted(PINNED))
def test_plane_numbers(case, engine_name):
    name, algorithm = case.split("/")
    task, overrides = CASES[name]
    s = load_settings(
        task, overrides={**overrides, "experiment": {"rollouts": 40, "engine": engine_name}}
    )
    cost = np.array(Session(s, algorithm, [3]).run_all().evaluations.noiseless_cost)[:, 0]
    np.testing.assert_allclose(cost[[0, 3, -1]], PINNED[case], rtol=RTOL, atol=0.0)
