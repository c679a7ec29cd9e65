"""What one worker may hold (coordinator/quota.py): pure bookkeeping, driven by hand."""

from coordinator.quota import FIRST_QUARANTINE, START_ALLOWANCE, STRIKES, Standing, WorkerQuota


def test_a_new_worker_gets_the_start_allowance_and_a_working_one_what_it_returns():
    q = WorkerQuota(window=2.0, newcomer_pool=100)
    assert q.allowance("w", 0.0) == START_ALLOWANCE
    q.dispatched("w", START_ALLOWANCE)
    assert q.allowance("w", 0.0) == 0  # it holds all it may
    for k in range(START_ALLOWANCE):
        q.released("w")
        q.returned("w", 0.1 + k * 0.01)
    # 8 results in this window: it may hold 2 x 8 + 8
    assert q.allowance("w", 0.5) == 2 * START_ALLOWANCE + START_ALLOWANCE


def test_a_worker_that_never_answers_gets_less_then_none_then_probation():
    q = WorkerQuota(window=2.0, newcomer_pool=100)
    given = []
    for sweep in range(STRIKES - 1):  # each sweep finds all it was given expired: one strike each
        n = q.allowance("liar", float(sweep))
        q.dispatched("liar", n)
        given.append(n)
        assert q.expired("liar", sweep + 0.5, n) is None
    assert given == [8, 4, 2, 1, 1, 1, 1]  # halved with every strike, never below one
    assert q.standing("liar", 7.0) is Standing.WARNED
    q.dispatched("liar", q.allowance("liar", 7.0))
    assert q.expired("liar", 7.5) == FIRST_QUARANTINE  # the eighth strike
    assert q.allowance("liar", 7.5 + FIRST_QUARANTINE - 0.1) == 0
    assert q.standing("liar", 8.0) is Standing.QUARANTINED
    after = 7.5 + FIRST_QUARANTINE
    assert q.standing("liar", after) is Standing.PROBATION and q.allowance("liar", after) == 1
    q.dispatched("liar")
    assert q.allowance("liar", after) == 0  # one at a time on probation
    assert q.expired("liar", after + 2) == 2 * FIRST_QUARANTINE  # straight back, for twice as long
    assert q.quarantines("liar") == 2


def test_a_worker_dropping_a_whole_batch_at_once_takes_one_strike():
    q = WorkerQuota(window=2.0, newcomer_pool=100)
    q.dispatched("w", START_ALLOWANCE)
    assert q.expired("w", 3.0, START_ALLOWANCE) is None  # eight tasks, one sweep: one strike
    assert q.standing("w", 3.0) is Standing.WARNED and q.allowance("w", 3.0) == START_ALLOWANCE // 2


def test_a_result_clears_strikes_and_probation():
    q = WorkerQuota(window=2.0, newcomer_pool=100)
    q.dispatched("w", 3)
    for _ in range(3):
        q.expired("w", 1.0)
    assert q.allowance("w", 1.0) == START_ALLOWANCE >> 3
    q.returned("w", 1.5)
    assert q.standing("w", 1.5) is Standing.GOOD and q.allowance("w", 1.5) == 2 * 1 + START_ALLOWANCE


def test_new_ids_share_one_pool_so_a_stranger_cannot_take_more_under_fresh_names():
    q = WorkerQuota(window=2.0, newcomer_pool=20)
    taken = 0
    for i in range(100):  # a hundred made-up ids, each asking for all it may
        n = q.allowance(f"sybil-{i}", 0.0)
        q.dispatched(f"sybil-{i}", n)
        taken += n
    assert taken == 20
    q.dispatched("honest", 0)
    q.returned("honest", 0.1)  # a worker with a record is judged on its own
    assert q.allowance("honest", 0.2) == 2 + START_ALLOWANCE
    for i in range(100):  # expiring frees the pool again
        q.expired(f"sybil-{i}", 3.0, q.holding(f"sybil-{i}"))
    assert q.allowance("late-newcomer", 3.0) == START_ALLOWANCE


def test_results_age_out_of_the_window():
    q = WorkerQuota(window=1.0, newcomer_pool=100)
    q.returned("w", 0.0)
    for k in range(10):
        q.returned("w", 0.1 + k * 0.01)
    assert q.allowance("w", 0.5) == 2 * 11 + START_ALLOWANCE
    assert q.allowance("w", 1.5) == 2 * 11 + START_ALLOWANCE  # the window before still counts
    assert q.allowance("w", 5.0) == START_ALLOWANCE  # long silent: back to the start allowance


def test_a_convicted_worker_is_quarantined_at_once_for_longer_each_time():
    q = WorkerQuota(window=2.0, newcomer_pool=100)
    q.dispatched("liar", 1)
    q.released("liar")
    q.returned("liar", 0.0)  # a proven worker with a good record
    assert q.convicted("liar", 1.0) == FIRST_QUARANTINE
    assert q.allowance("liar", 1.0 + FIRST_QUARANTINE - 0.1) == 0
    assert q.standing("liar", 1.5) is Standing.QUARANTINED
    assert q.allowance("liar", 1.0 + FIRST_QUARANTINE) == 1  # then probation: one task at a time
    assert q.convicted("liar", 10.0) == 2 * FIRST_QUARANTINE
    assert q.quarantines("liar") == 2
