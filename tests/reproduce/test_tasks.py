"""The report's evaluations as tasks, computed ahead in worker processes (dial_trl/reproduce/tasks.py)."""

import pytest
import torch

from dial_trl import keys
from dial_trl.data import load_benchmark
from dial_trl.policy.normalizer import Normalizer
from dial_trl.reproduce.cache import EvalCache
from dial_trl.reproduce.tasks import EvalTask, warm_cache
from dial_trl.runtime.checkpoint import save_checkpoint
from dial_trl.runtime.policy_io import make_policy, policy_from_checkpoint

CFG = {"dim": 32, "encoder_depth": 1, "head_depth": 1, "heads": 2, "image_keys": [keys.BEV]}
SETTINGS = {"benchmark": "smoke", "num_steps": 3}


def checkpoint(path, seed, **extra):
    torch.manual_seed(seed)
    policy = make_policy(CFG, Normalizer.identity())
    save_checkpoint(path, {"model": policy.state_dict(), "model_config": CFG, **extra})
    return path


@pytest.fixture()
def setup(smoke_benchmark, tmp_path):
    pool = load_benchmark(smoke_benchmark, (keys.BEV,)).pool.frames[:5]
    a, b = checkpoint(tmp_path / "a.pt", 0), checkpoint(tmp_path / "b.pt", 1, unconditional=True)
    props = {**SETTINGS, "n": 8}
    tasks = [
        EvalTask("proposals-gt", a, props),
        EvalTask("proposals-pooled", a, props),
        EvalTask("proposals-unconditional", b, props),
        EvalTask("diversity", a, SETTINGS),
        EvalTask("diversity-null", b, SETTINGS),
        EvalTask("adherence", a, SETTINGS),
        EvalTask("adherence-adaptive", a, {**SETTINGS, "cfg_weight": 1.5, "cfg_slope": 0.75}),
    ]
    return pool, tasks, tmp_path


def same(x, y):
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
    if isinstance(x, torch.Tensor):
        return torch.equal(x, y)
    return x == y


@pytest.mark.slow
def test_workers_fill_the_cache_with_what_the_sequential_pass_computes(setup):
    pool, tasks, tmp = setup
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' thread count: then the results are the same bits
    try:
        want = [t.compute(policy_from_checkpoint(t.ckpt)[0], pool) for t in tasks]
    finally:
        torch.set_num_threads(threads)
    cache = EvalCache(tmp / "cache")
    got = warm_cache([*tasks, tasks[0]], cache, pool, jobs=2, threads=1)  # a repeated task runs once
    assert sorted(got["computed"]) == sorted(t.what for t in tasks) and got["jobs"] == 2
    reader = EvalCache(tmp / "cache")
    for task, value in zip(tasks, want, strict=True):
        assert same(task.get(reader, None, pool), value), task.what
    assert reader.computed == 0  # everything was read back
    assert warm_cache(tasks, reader, pool, jobs=2)["computed"] == []  # nothing left to do
    assert tasks[0].get(reader, None, pool).shape == (5, 8)  # scores [F, N]


@pytest.mark.slow
def test_evaluations_as_submitit_jobs_fill_the_cache_with_the_sequential_values(setup):
    """With a submitit launcher (its local executor: each evaluation a process of its own) every missing evaluation
    is one job; the pool travels as a memory-mapped copy beside the cache; the values are the sequential pass's."""
    pytest.importorskip("submitit")
    from dial_trl.reproduce.launchers import SubmititLauncher

    pool, tasks, tmp = setup
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # each job's thread count (cpus_per_job 1): then the results are the same bits
    try:
        want = [t.compute(policy_from_checkpoint(t.ckpt)[0], pool) for t in tasks[:3]]
    finally:
        torch.set_num_threads(threads)
    cache = EvalCache(tmp / "cache")
    launcher = SubmititLauncher(tmp / "submitit", cluster="local", cpus_per_job=1, retries=0)
    got = warm_cache(tasks[:3], cache, pool, jobs=1, launcher=launcher)  # jobs=1 would compute nothing ahead
    assert sorted(got["computed"]) == sorted(t.what for t in tasks[:3]) and got["jobs"] == 3
    assert len(list((tmp / "submitit" / "evaluations").glob("*_submitted.pkl"))) == 3  # one job per evaluation
    reader = EvalCache(tmp / "cache")
    for task, value in zip(tasks[:3], want, strict=True):
        assert same(task.get(reader, None, pool), value), task.what
    assert reader.computed == 0
    assert [p.name for p in (tmp / "cache" / "pools").iterdir()] and not any(
        p.name.startswith(".") for p in (tmp / "cache" / "pools").iterdir()
    )


def test_one_job_computes_nothing_ahead(setup):
    pool, tasks, tmp = setup
    assert warm_cache(tasks, EvalCache(tmp / "cache"), pool, jobs=1) == {"computed": [], "seconds": 0.0, "jobs": 1}
    assert not (tmp / "cache").exists()


@pytest.mark.slow
def test_a_failing_task_names_its_checkpoint_and_keeps_what_finished(setup):
    pool, tasks, tmp = setup
    broken = tmp / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    cache = EvalCache(tmp / "cache")
    with pytest.raises(RuntimeError, match=r"adherence of .*broken\.pt failed in a worker"):
        warm_cache([tasks[3], EvalTask("adherence", broken, SETTINGS)], cache, pool, jobs=2, threads=1)
    assert cache.has("diversity", [tasks[3].ckpt], SETTINGS)  # the other worker's result was stored


def test_a_task_states_what_it_needs():
    with pytest.raises(ValueError, match="one of"):
        EvalTask("best-of-k", "a.pt", SETTINGS)
    with pytest.raises(ValueError, match=r"needs \['n'\]"):
        EvalTask("proposals-gt", "a.pt", SETTINGS)
    with pytest.raises(ValueError, match=r"needs \['num_steps'\]"):
        EvalTask("diversity", "a.pt", {"benchmark": "x"})
    with pytest.raises(ValueError, match=r"needs \['cfg_slope'\]"):
        EvalTask("adherence-adaptive", "a.pt", {**SETTINGS, "cfg_weight": 1.5})


def test_the_adaptive_adherence_task_is_intent_adherence_under_its_slope(setup):
    from dial_trl.evaluation.adherence import Adherence, intent_adherence

    pool, tasks, _ = setup
    task = tasks[-1]
    policy = policy_from_checkpoint(task.ckpt)[0]
    got = Adherence.from_state(task.compute(policy, pool))
    want = intent_adherence(policy, pool, cfg_weights=(1.5,), num_steps=3, cfg_slope=0.75, all_intents=False)[1.5]
    assert got.cfg_slope == 0.75 and got.counts == want.counts
    assert got.metrics() == pytest.approx(want.metrics(), nan_ok=True)
    assert "adherence-a0.75/w1.5/non_logged" in got.metrics()


def test_the_progress_bar_advances_as_each_evaluation_finishes(monkeypatch, tmp_path):
    """The bar moves when a worker finishes a task, not once when the last one does (it sat at 0/93 for an hour)."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from dial_trl.reproduce import tasks as module

    moved = threading.Event()
    updates = []

    class Bar:
        def __init__(self, total, **_):
            self.total = total

        def __enter__(self):
            return self

        def __exit__(self, *_):
            return False

        def update(self, n):
            updates.append(n)
            moved.set()

    class Threads(ThreadPoolExecutor):  # the executor's interface, without processes
        def __init__(self, workers, mp_context=None, initializer=None, initargs=()):
            super().__init__(workers)

    def run(task):
        if task.what == "adherence" and not moved.wait(5):  # the slow task ends only once the bar has moved
            raise TimeoutError("the bar had not moved while a finished task waited for the last one")

    monkeypatch.setattr(module, "ProcessPoolExecutor", Threads)
    monkeypatch.setattr(module, "_run_task", run)
    monkeypatch.setattr(module, "tqdm", Bar)
    (tmp_path / "a.pt").write_bytes(b"a")
    (tmp_path / "b.pt").write_bytes(b"b")
    tasks = [EvalTask("adherence", tmp_path / "a.pt", SETTINGS), EvalTask("diversity", tmp_path / "b.pt", SETTINGS)]
    got = warm_cache(tasks, EvalCache(tmp_path / "cache"), None, jobs=2, threads=1)
    assert updates == [1, 1] and sorted(got["computed"]) == ["adherence", "diversity"]
