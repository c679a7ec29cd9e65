import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from farm.forces import BASIS, BSplineCurve, _solved, cubic_weights, force_table, step_times
from farm.genome import instruction_genome, spline_genome

DT, N, T_END = 0.01, 300, 3.0
MAX = (3.0, 3.0, 3.0)


@given(st.floats(0.0, 1.0))
def test_cubic_weights_sum_to_one_and_match_basis_matrix(u):
    w = cubic_weights(u)
    assert sum(w) == pytest.approx(1.0, abs=1e-12)
    assert np.allclose(np.array([1, u, u**2, u**3]) @ BASIS[3], w, atol=1e-12)


def test_corrected_basis_joins_where_the_printed_one_jumps():
    # End of one segment and start of the next must give the same weights (shifted by one point).
    end, start = cubic_weights(1.0), cubic_weights(0.0)
    assert np.allclose(end[1:], start[:3]) and end[0] == pytest.approx(0.0)

    def printed(u):  # eq. (4) exactly as printed in the paper
        return (
            -(u**3) / 6 + u**2 / 2 - u / 2 + 1 / 6,
            u**3 / 2 - u**2 + 2 / 3,
            -(u**3) / 6 + u**2 / 2 + u / 2 + 1 / 6,
            -(u**3) / 6,
        )

    assert np.allclose(printed(1.0), (0, 1 / 6, 1, -1 / 6))
    assert not np.allclose(printed(1.0)[1:], printed(0.0)[:3])


def test_values_match_the_basis_computed_by_hand():
    # Points (0,0) (1,2) (2,-1) (3,0): the curve's segment 1 uses the extended polygon points 1..4.
    c = BSplineCurve.through([1.0, 2.0], [2.0, -1.0], 3.0)
    assert c.degree == 3
    ext = np.array([[-1.0, -2.0], [0.0, 0.0], [1.0, 2.0], [2.0, -1.0], [3.0, 0.0], [4.0, 1.0]])
    assert np.allclose(c.control, ext)
    u = 0.3
    w = cubic_weights(u)
    by_hand = sum(wi * p for wi, p in zip(w, ext[1:5], strict=True))
    seg, uu = c.parameter([by_hand[0]])
    assert seg[0] == 1 and uu[0] == pytest.approx(u, abs=1e-12)
    assert c([by_hand[0]])[0] == pytest.approx(by_hand[1], abs=1e-12)


control_sets = st.lists(st.tuples(st.floats(0.0, 3.0), st.floats(-3.0, 3.0)), min_size=0, max_size=12)


@given(control_sets)
def test_boundaries_are_zero_and_time_is_inverted(points):
    t, v = (np.array([p[i] for p in points]) for i in (0, 1))
    c = BSplineCurve.through(t, v, T_END)
    assert c([0.0, T_END]) == pytest.approx([0.0, 0.0], abs=1e-9)
    ts = np.linspace(0, T_END, 97)
    seg, u = c.parameter(ts)
    x = np.array([np.polyval(c.coef_t[s][::-1], uu) for s, uu in zip(seg, u, strict=True)])
    assert np.allclose(x, ts, atol=1e-9)


@given(
    st.lists(
        st.tuples(st.floats(0.05, 2.95), st.floats(-3.0, 3.0)),
        min_size=2,
        max_size=10,
        unique_by=lambda p: round(p[0], 2),
    )
)
def test_curve_and_two_derivatives_are_continuous_at_segment_joins(points):
    c = BSplineCurve.through([p[0] for p in points], [p[1] for p in points], T_END)
    assert c.degree == 3
    for s in range(len(c.coef_t) - 1):
        left = c.derivatives(s, 1.0)
        right = c.derivatives(s + 1, 0.0)
        # value, dv/du, d2v/du2 (the spline parameter) and df/dt, d2f/dt2 (time)
        assert np.allclose(left[:3], right[:3], rtol=1e-9, atol=1e-9)
        assert np.allclose(left[3:], right[3:], rtol=1e-6, atol=1e-6)


def test_few_points_fall_back_to_lower_order():
    assert BSplineCurve.through([], [], T_END).degree == 1
    assert np.all(BSplineCurve.through([], [], T_END)(np.linspace(0, 3, 11)) == 0)
    quad = BSplineCurve.through([1.5], [2.0], T_END)
    assert quad.degree == 2
    # Quadratic with doubled ends: the middle of the curve is the average of the middle weights.
    assert quad([1.5])[0] == pytest.approx(2.0 * 0.75, abs=1e-9)
    assert BSplineCurve.through([1.0, 2.0], [1.0, 1.0], T_END).degree == 3


def test_spline_force_table_ignores_gene_order_and_saturates():
    pts = [(0, 0.5, 2.9), (0, 1.0, 3.0), (1, 2.0, -1.0), (0, 1.0, -3.0)]
    a = force_table(spline_genome(pts), DT, N, T_END, MAX)
    b = force_table(spline_genome(pts[::-1]), DT, N, T_END, MAX)
    assert a.tobytes() == b.tobytes()
    assert np.all(a[:, 2] == 0) and a[0, 0] == 0.0
    limited = force_table(spline_genome([(0, 1.0, 3.0), (0, 1.1, 3.0)]), DT, N, T_END, (1.0, 1.0, 1.0))
    assert limited.max() == 1.0


def test_instructions_act_in_their_window_and_overlaps_add():
    g = instruction_genome([(0, 0.1, 0.2, 1.0), (0, 0.2, 0.2, 0.5), (2, 2.99, 1.0, -1.0)])
    table = force_table(g, DT, N, T_END, MAX)
    times = np.arange(N) * DT
    assert table.shape == (N, 3)
    assert np.all(table[(times < 0.1 - 1e-9), 0] == 0)
    assert table[15, 0] == 1.0  # t = 0.15: first only
    assert table[25, 0] == 1.5  # t = 0.25: both overlap and add
    assert table[35, 0] == 0.5
    assert table[45, 0] == 0.0
    assert table[-1, 2] == -1.0 and np.all(table[:, 1] == 0)


def test_instruction_sum_saturates_at_max_force():
    g = instruction_genome([(1, 0.0, 1.0, 2.0), (1, 0.0, 1.0, 2.0)])
    assert force_table(g, DT, N, T_END, MAX)[0, 1] == 3.0


def test_instruction_table_does_not_depend_on_order():
    rng = np.random.default_rng(3)
    genes = [
        (int(rng.integers(3)), rng.uniform(0, 3), rng.uniform(0, 1), rng.uniform(-1, 1)) for _ in range(50)
    ]
    a = force_table(instruction_genome(genes), DT, N, T_END, MAX)
    b = force_table(instruction_genome(genes[::-1]), DT, N, T_END, MAX)
    assert a.tobytes() == b.tobytes()


@given(st.lists(st.tuples(st.integers(0, 2), st.floats(0.0, 3.0), st.floats(-3.0, 3.0)), max_size=15))
def test_spline_force_table_equals_each_joints_curve(genes):
    g = spline_genome(genes)
    table = force_table(g, DT, N, T_END, (10.0, 10.0, 10.0))
    times = np.arange(N) * DT
    for j in range(3):
        mine = g.joints == j
        curve = BSplineCurve.through(g.values[mine, 0], g.values[mine, 1], T_END, min_gap=DT)
        assert np.allclose(table[:, j], curve(times), atol=1e-9)


@pytest.mark.parametrize("dt", [1 / 240, 0.01, 1 / 3])
def test_an_instruction_on_whole_steps_covers_exactly_those_steps(dt):
    # k * dt and m * dt round both ways; [start, start + duration) must still be steps k .. k + m - 1
    n = round(3.0 / dt)
    for k in range(n):
        for m in (1, 2, 3, 7, n):
            g = instruction_genome([(0, k * dt, min(m * dt, 3.0), 1.0)])
            covered = np.flatnonzero(force_table(g, dt, n, 3.0, MAX)[:, 0])
            assert covered.tolist() == list(range(k, min(n, k + m))), (k, m)


def test_an_instruction_starting_between_steps_waits_for_the_next_one():
    table = force_table(instruction_genome([(1, 0.105, 0.01, 1.0)]), DT, N, T_END, MAX)
    assert np.flatnonzero(table[:, 1]).tolist() == [11]  # t = 0.11 is the only step start in [0.105, 0.115)


# Times from a small set, so that control points coincide often (with each other and the fixed zeros).
crowded_genes = st.lists(
    st.tuples(st.integers(0, 2), st.sampled_from([0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 3.0]), st.floats(-3.0, 3.0)),
    max_size=14,
)


@given(crowded_genes)
def test_coincident_control_times_never_make_the_force_jump(genes):
    g = spline_genome(genes)
    fine = 1e-5
    for j in range(3):
        mine = g.joints == j
        curve = BSplineCurve.through(g.values[mine, 0], g.values[mine, 1], T_END, min_gap=DT)
        for t0 in (0.0, 0.5, 1.0, 2.99):
            ts = t0 + np.arange(0, 0.02, fine)
            f = curve(ts)
            # |df/dt| <= (largest value step between neighbours) / (smallest time step) <= 2 max / gap
            assert np.abs(np.diff(f)).max() <= 2 * 3.0 / DT * fine * (1 + 1e-6) + 1e-9, (j, t0)
        assert curve([0.0])[0] == 0.0  # the smooth start: from exactly zero, with bounded slope


def test_coincident_control_points_act_like_points_one_step_apart():
    two_at_zero = force_table(spline_genome([(2, 0.0, 3.0), (2, 0.0, -3.0)]), DT, N, T_END, MAX)
    one_step_apart = force_table(spline_genome([(2, DT, -3.0), (2, 2 * DT, 3.0)]), DT, N, T_END, MAX)
    assert np.allclose(two_at_zero, one_step_apart, atol=1e-12)
    assert two_at_zero[0, 2] == 0.0 and np.abs(two_at_zero[:, 2]).max() > 0.1  # the genes still act


def test_genomes_that_share_their_control_times_share_one_solved_time_axis_with_identical_tables():
    # CMA-ES's candidates: the same control times on every joint, other values
    rng = np.random.default_rng(4)
    times = np.linspace(0.3, 2.7, 8)
    genomes = [
        spline_genome(
            [(j, t, v) for j in range(3) for t, v in zip(times, rng.uniform(-1, 1, 8), strict=True)]
        )
        for _ in range(6)
    ]
    _solved.cache_clear()
    tables = [force_table(g, DT, N, T_END, MAX) for g in genomes]
    assert _solved.cache_info().hits == len(genomes) - 1 and _solved.cache_info().misses == 1
    assert len({t.tobytes() for t in tables}) == len(genomes)  # the values still differ
    for g, table in zip(genomes, tables, strict=True):
        _solved.cache_clear()
        assert force_table(g, DT, N, T_END, MAX).tobytes() == table.tobytes()  # solved afresh: the same bits
        for j in range(3):  # and each joint's own curve, whose time is solved on its own
            curve = BSplineCurve.through(g.values[g.joints == j, 0], g.values[g.joints == j, 1], T_END, DT)
            assert np.allclose(table[:, j], np.clip(curve(step_times(DT, N)), -MAX[j], MAX[j]), atol=1e-9)
    seg, u = _solved.__wrapped__(b"\0" * 32, 1, np.array([0.5]).tobytes())
    assert not seg.flags.writeable and not u.flags.writeable  # shared by every caller
