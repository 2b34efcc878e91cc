"""The FMU steps' inlined fast paths (the SwingTable's one-call plant step, its inclinometer pair, the cylinder's
sensor quantisation) equal the functions they stand for, bit for bit."""
import math
import struct

import numpy as np
import pytest

from twin.core.geometry import PITCH, ROLL, LayerGeometry, PlantParams
from twin.core.plant import (contact_deflection_mm, inclinometer_pair_rad, inclinometer_rad, layer_forces_N,
                             pose_rad, table_outputs_scalar)


def _bits(values):
    return struct.pack(f"{len(values)}d", *values)


def _composed(lens, payload, params, pitch=PITCH, roll=ROLL):
    p, q = pose_rad(*lens, params, payload, pitch, roll)
    return (p, q, *layer_forces_N(p, lens[0], lens[1], payload, pitch),
            *layer_forces_N(q, lens[2], lens[3], payload, roll), contact_deflection_mm(payload, params))


def _random_case(rng):
    params = PlantParams(delta_pitch_side1_mm=float(rng.normal(0, 0.3)), delta_pitch_side2_mm=float(rng.normal(0, 0.3)),
                         delta_roll_side1_mm=float(rng.normal(0, 0.5)), delta_roll_side2_mm=float(rng.normal(0, 0.5)),
                         L4_mm=float(rng.uniform(80, 300)), L5_mm=float(rng.uniform(80, 300)),
                         contact_stiffness_N_per_mm=float(rng.uniform(1e3, 1e5)),
                         pulleys_per_side=int(rng.integers(1, 5)))
    lens = tuple(float(rng.uniform(g.s_min_mm, g.s_max_mm)) for g in (PITCH, PITCH, ROLL, ROLL))
    payload = float(rng.choice([0.0, 2500.0, rng.uniform(0, 5000)]))
    return lens, payload, params


def test_table_outputs_equal_the_composed_functions_bitwise():
    rng = np.random.default_rng(7)
    for _ in range(3000):
        lens, payload, params = _random_case(rng)
        assert _bits(table_outputs_scalar(*lens, payload, params)) == _bits(_composed(lens, payload, params))


def test_table_outputs_with_other_geometry():
    pitch = LayerGeometry("pitch", r_mm=230.0, m_mm=150.0, s_m_mm=200.0, s_max_mm=260.0, s_min_mm=140.0,
                          l_mm=400.0, L_mm=140.0)
    lens = (201.0, 199.5, 170.0, 171.0)
    got = table_outputs_scalar(*lens, 1200.0, PlantParams(), pitch, ROLL)
    assert _bits(got) == _bits(_composed(lens, 1200.0, PlantParams(), pitch, ROLL))


@pytest.mark.parametrize("lens", [(1e3, 1e3, 155.0, 155.0), (180.0, 180.0, 1e-3, 1e-3),
                                  (math.inf, 180.0, 155.0, 155.0), (180.0, 180.0, math.nan, 155.0)])
def test_table_outputs_refuse_what_the_mechanism_cannot_reach(lens):
    with pytest.raises(ValueError, match="outside the mechanism|must be finite"):
        table_outputs_scalar(*lens, 0.0, PlantParams())


def test_inclinometer_pair_equals_two_calls_bitwise():
    rng = np.random.default_rng(3)
    for quantum in (0.001, 0.0, 0.01):
        params = PlantParams(incl_bias_pitch_deg=0.01, incl_bias_roll_deg=-0.02, incl_noise_deg=0.005,
                             incl_quantum_deg=quantum)
        for _ in range(2000):
            p, r = (float(v) for v in rng.uniform(-0.2, 0.2, 2))
            n0, n1 = (float(v) for v in rng.standard_normal(2))
            want = (inclinometer_rad(p, params.incl_bias_pitch_deg, n0 * params.incl_noise_deg, quantum),
                    inclinometer_rad(r, params.incl_bias_roll_deg, n1 * params.incl_noise_deg, quantum))
            assert _bits(inclinometer_pair_rad(p, r, n0, n1, params)) == _bits(want)


def test_quantised_is_round_times_quantum_bitwise():
    """The cylinder's sensor quantisation without ``round``: the same bits as round(v / q) * q, ties (to even),
    −0.0, tiny and huge quotients (beyond 2**51 it calls ``round``) included."""
    from twin.core.hydraulics import ROUND_LIMIT, quantised

    rng = np.random.default_rng(11)
    q = 0.001
    values = list(rng.uniform(-2000, 2000, 20000)) + list(rng.standard_normal(2000) * 1e-3)
    values += [k * q / 2 for k in range(-41, 42)]                       # ties at every half quantum
    values += [(k + 0.5) for k in range(-6, 6)]                        # exact halves with q = 1
    values += [-0.0, 0.0, 5e-324, -5e-324, ROUND_LIMIT * q * 0.999, ROUND_LIMIT * q * 4, -1e300, 1e300]
    for quantum in (q, 1.0, 0.25, 3e-7):
        for v in map(float, values):
            want = round(v / quantum) * quantum
            assert _bits([quantised(v, quantum)]) == _bits([want]), (v, quantum)
    assert quantised(1.2345, 0.0) == 1.2345
    with pytest.raises(OverflowError):   # as round() itself: an infinite reading has no nearest integer
        quantised(math.inf, q)


def test_cylinder_refuses_non_finite_inputs_and_only_those():
    """One ``isfinite`` of the sum first: a finite sum means finite inputs; an overflowing sum of finite inputs
    is not refused as non-finite."""
    from twin.core import hydraulics as hy

    p = hy.CylinderParams()
    state = hy.initial_state(p).as_tuple()
    for bad in (math.nan, math.inf, -math.inf):
        for args in ((bad, 0.0, 1e-3), (p.length_start_mm, bad, 1e-3), (p.length_start_mm, 0.0, bad)):
            with pytest.raises(ValueError, match="non-finite input"):
                hy.advance_values(p, state, *args)
    out = hy.advance_values(p, state, 1.7e308, 1.7e308, 1e-3)   # the sum overflows, every input is finite
    assert len(out) == 5
