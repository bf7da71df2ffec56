import pytest

from drystone.planning.executor import LocalExecutor


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_job_order_with_the_shared_data(workers):
    jobs = [[("i", i)] for i in range(7)]
    results = list(LocalExecutor(workers).map_shared(dict, jobs, {"shared": "fields"}))  # dict(job, **shared)
    assert results == [{"i": i, "shared": "fields"} for i in range(7)]


def test_bad_worker_counts_are_refused():
    for workers in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            LocalExecutor(workers)


def test_the_worker_count_is_the_one_asked_for():
    assert LocalExecutor(3).workers == 3 and LocalExecutor(1).workers == 1 and LocalExecutor().workers >= 1
