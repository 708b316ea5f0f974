"""dial_trl.reproduce.orchestration: trainings one after another, or side by side with their share of the cores."""

import json
import textwrap
from dataclasses import replace as dataclasses_replace

import pytest

from dial_trl.reproduce.orchestration import RecipeRun, run_recipes, threads_per_job

# A stand-in recipe: records its arguments, announces itself, then (``--wait_for NAME``) waits until the run
# NAME has announced itself too, which only happens when the two run at the same time; ``--fail`` exits 3;
# ``--linger S`` stays S seconds longer.
STUB = textwrap.dedent(
    """
    import json, sys, time
    from pathlib import Path
    argv = sys.argv[1:]
    run_dir = Path(argv[argv.index("--run.dir") + 1])
    marks = Path(argv[argv.index("--marks") + 1])
    run_dir.mkdir(parents=True)
    (run_dir / "argv.json").write_text(json.dumps(argv))
    (marks / run_dir.name).touch()
    print(f"stub {run_dir.name} says hello", flush=True)
    if "--fail" in argv:
        print("boom: the stub was told to fail", file=sys.stderr)
        sys.exit(3)
    if "--wait_for" in argv:
        other = marks / argv[argv.index("--wait_for") + 1]
        t0 = time.time()
        while not other.exists():
            if time.time() - t0 > 60:
                sys.exit(f"{other.name} never started beside {run_dir.name}")
            time.sleep(0.05)
    if "--linger" in argv:  # stay in flight a while longer (after the run it waited for has come and gone)
        time.sleep(float(argv[argv.index("--linger") + 1]))
    if "--during" in argv:  # fail unless the run NAME has started and not yet finished
        other = marks / argv[argv.index("--during") + 1]
        while not other.exists():
            time.sleep(0.05)
        if other.with_name(other.name + ".done").exists():
            sys.exit(f"{other.name} had already finished")
    if "--needs_done" in argv:  # fail unless the run NAME had already finished when this one started
        if not (marks / (argv[argv.index("--needs_done") + 1] + ".done")).exists():
            sys.exit("started before the run it needs had finished")
    (marks / (run_dir.name + ".done")).touch()
    """
)


@pytest.fixture
def stub(tmp_path):
    recipes = tmp_path / "recipes"
    recipes.mkdir()
    (recipes / "stub.py").write_text(STUB)
    marks = tmp_path / "marks"
    marks.mkdir()

    def run(name, *extra, after=()):
        args = ("--marks", str(marks), *extra)
        return RecipeRun("stub.py", tmp_path / "runs" / "grp" / name, args, lambda p: True, after=after)

    return recipes, run, tmp_path


def test_threads_per_job_shares_the_cpus_out():
    assert [threads_per_job(j, cpus=2) for j in (1, 2, 3)] == [2, 1, 1]
    assert threads_per_job(4, cpus=16) == 4
    with pytest.raises(ValueError, match="jobs must be an integer >= 1"):
        threads_per_job(0)


def test_two_jobs_run_side_by_side_with_a_thread_each_and_their_own_logs(stub):
    recipes, run, tmp = stub
    runs = [run("a", "--wait_for", "b"), run("b", "--wait_for", "a"), run("c", "--run.threads", "7")]
    spent = run_recipes(runs, data=tmp, jobs=2, log_dir=tmp / "logs", recipes_dir=recipes)
    assert set(spent) == {"grp/a", "grp/b", "grp/c"}  # a and b each waited for the other: they overlapped
    argv = {r.run_dir.name: json.loads((r.run_dir / "argv.json").read_text()) for r in runs}
    threads = str(threads_per_job(2))
    assert argv["a"][argv["a"].index("--run.threads") + 1] == threads
    assert argv["c"].count("--run.threads") == 1 and "7" in argv["c"]  # a run's own setting is kept
    assert "stub b says hello" in (tmp / "logs" / "grp-b.log").read_text()


def test_a_failing_job_stops_new_starts_lets_the_others_finish_and_names_its_log(stub):
    recipes, run, tmp = stub
    # "slow" outlives "bad" by seconds, so its slot frees only after the failure was seen (without --linger it could
    # finish in the same instant as "bad" and hand its slot to "later" first: a CI run once did)
    runs = [run("bad", "--fail"), run("slow", "--wait_for", "bad", "--linger", "3"), run("later")]
    with pytest.raises(SystemExit) as err:
        run_recipes(runs, data=tmp, jobs=2, log_dir=tmp / "logs", recipes_dir=recipes)
    msg = str(err.value)
    assert "grp/bad" in msg and "status 3" in msg and "boom: the stub was told to fail" in msg
    assert str(tmp / "logs" / "grp-bad.log") in msg
    assert (runs[1].run_dir / "argv.json").exists()  # in flight beside the failure: finished
    assert not runs[2].run_dir.exists()  # never started after it


def test_a_run_waits_for_its_prerequisite_while_a_ready_run_takes_the_free_slot(stub):
    recipes, run, tmp = stub
    # "second" is listed before "free" but needs "first": "free" takes the second slot at once (it checks that
    # "first" is still in flight), and "second" starts only after "first" has finished
    runs = [
        run("first", "--linger", "3"),
        run("second", "--needs_done", "first", after=("grp/first",)),
        run("free", "--during", "first"),
    ]
    spent = run_recipes(runs, data=tmp, jobs=2, log_dir=tmp / "logs", recipes_dir=recipes)
    assert set(spent) == {"grp/first", "grp/second", "grp/free"}
    # the same queue one at a time keeps the listed order, which respects the prerequisite
    for r in runs:
        r.run_dir.rename(r.run_dir.with_name(r.run_dir.name + "-jobs2"))
    (tmp / "marks" / "first.done").unlink()
    solo = [runs[0], runs[1]]
    assert set(run_recipes(solo, data=tmp, jobs=1, recipes_dir=recipes)) == {"grp/first", "grp/second"}


def test_a_failed_prerequisite_keeps_its_dependents_from_starting(stub):
    recipes, run, tmp = stub
    runs = [run("bad", "--fail"), run("needs_bad", after=("grp/bad",)), run("other", "--linger", "1")]
    with pytest.raises(SystemExit, match="grp/bad"):
        run_recipes(runs, data=tmp, jobs=2, log_dir=tmp / "logs", recipes_dir=recipes)
    assert not runs[1].run_dir.exists()


def test_prerequisites_must_be_listed_runs_that_come_first(stub):
    recipes, run, tmp = stub
    with pytest.raises(ValueError, match="grp/b runs after grp/a, which is listed after it"):
        run_recipes([run("b", after=("grp/a",)), run("a")], data=tmp, jobs=2, log_dir=tmp, recipes_dir=recipes)
    with pytest.raises(ValueError, match="which is not among the runs"):
        run_recipes([run("b", after=("grp/zz",))], data=tmp, recipes_dir=recipes)
    with pytest.raises(ValueError, match="two runs are named 'grp/a'"):
        run_recipes([run("a"), run("a")], data=tmp, recipes_dir=recipes)
    assert not (tmp / "runs").exists()  # refused before anything started


def test_one_job_runs_in_this_terminal_without_a_threads_flag(stub, capfd):
    recipes, run, tmp = stub
    r = run("solo")
    run_recipes([r], data=tmp, jobs=1, recipes_dir=recipes)
    assert "--run.threads" not in json.loads((r.run_dir / "argv.json").read_text())
    assert "stub solo says hello" in capfd.readouterr().out
    assert not (tmp / "logs").exists()
    with pytest.raises(ValueError, match="needs a log_dir"):
        run_recipes([run("x")], data=tmp, jobs=2, recipes_dir=recipes)


def _finished_sft_run(run_dir, **changes):
    """A finished run directory as the SFT recipe leaves it: its last checkpoint records the config it trained."""
    import dataclasses

    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.config import config_dict
    from recipes.sft import SFTConfig

    cfg = SFTConfig()
    for group, fields in changes.items():
        setattr(cfg, group, dataclasses.replace(getattr(cfg, group), **fields))
    save_checkpoint(
        run_dir / "checkpoints" / "last.pt",
        {"config": config_dict(cfg), "step": cfg.optim.steps, "dataset_hash": None},
    )


def test_a_finished_run_is_reused_only_with_the_settings_asked_for(stub):
    from dial_trl.reproduce.orchestration import settings_check
    from dial_trl.runtime.config import parse_config
    from recipes.sft import RESUME_OVERRIDABLE, SFTConfig

    recipes, run, tmp = stub
    may_differ = (*RESUME_OVERRIDABLE, "run.dir", "run.exp_name")
    old = tmp / "runs" / "grp" / "old"
    _finished_sft_run(old, optim={"lr": 3e-4})
    # asked for another learning rate: refused with the field and both values, and nothing is started
    asked = parse_config(SFTConfig, ["--optim.lr", "1e-3"])
    r = RecipeRun(
        "stub.py", old, ("--marks", str(tmp / "marks")), lambda p: True, settings_check(SFTConfig, asked, may_differ)
    )
    with pytest.raises(SystemExit) as err:
        run_recipes([r], data=tmp, recipes_dir=recipes)
    assert "optim.lr: 0.0003 (the run) -> 0.001 (asked for now)" in str(err.value) and "--run_prefix" in str(err.value)
    assert not (old / "argv.json").exists()
    # the same settings but for the run options and the run length (judged by `done`): reused, nothing started
    asked = parse_config(SFTConfig, ["--optim.lr", "3e-4", "--run.threads", "1", "--optim.steps", "10"])
    r = dataclasses_replace(r, differs=settings_check(SFTConfig, asked, may_differ))
    assert run_recipes([r], data=tmp, recipes_dir=recipes) == {"grp/old": 0.0}
    assert not (old / "argv.json").exists()


def test_a_run_saved_before_a_field_existed_is_judged_by_what_it_trained_with(tmp_path):
    """A checkpoint written before ``loss.classifier_trains_encoder`` existed trained the classifier jointly with the
    encoder (the only behaviour then); today's recipe default is the detached classifier. Filling the missing field
    with today's default would call that run a detached one and reuse it for a row that asks for detached."""
    from dial_trl.reproduce.orchestration import settings_check
    from dial_trl.runtime.checkpoint import load_checkpoint
    from dial_trl.runtime.config import parse_config
    from recipes.sft import RESUME_OVERRIDABLE, SFTConfig

    old = tmp_path / "old"
    _finished_sft_run(old, loss={"classifier_trains_encoder": True, "p_scene_drop": 0.0})
    payload = load_checkpoint(old / "checkpoints" / "last.pt")
    for field in ("classifier_trains_encoder", "p_scene_drop"):  # as a checkpoint from before these fields has it
        del payload["config"]["loss"][field]
    today = settings_check(SFTConfig, parse_config(SFTConfig, []), RESUME_OVERRIDABLE)
    assert SFTConfig().loss.classifier_trains_encoder is False and SFTConfig().loss.p_scene_drop == 0.1
    assert today(payload) == {"loss.classifier_trains_encoder": (True, False), "loss.p_scene_drop": (0.0, 0.1)}
    coupled = ["--loss.classifier_trains_encoder", "true", "--loss.p_scene_drop", "0"]
    assert settings_check(SFTConfig, parse_config(SFTConfig, coupled), RESUME_OVERRIDABLE)(payload) == {}


def test_a_finished_grpo_run_is_not_reused_once_its_sft_model_was_retrained(stub):
    """The report reused a finished GRPO run although the SFT checkpoint it started from had been retrained at the
    same path: GRPO from model A shown beside SFT model B. The run names the SFT checkpoint's hash it started from
    (``sft_sha256``); a different hash now is refused and nothing is started."""
    import hashlib

    from dial_trl.runtime.checkpoint import save_checkpoint
    from dial_trl.runtime.config import config_dict
    from recipes.report import recipe_run

    recipes, _, tmp = stub
    sft = tmp / "sft" / "last.pt"
    sft.parent.mkdir()
    sft.write_bytes(b"model B")
    run_dir = tmp / "runs" / "grp" / "multi"
    run, cfg = recipe_run("grpo_multi_intent.py", run_dir, ["--preset", "smoke", "--init.sft_checkpoint", str(sft)])
    finished = {"config": config_dict(cfg), "iteration": cfg.optim.iterations, "dataset_hash": None}
    save_checkpoint(
        run_dir / "checkpoints" / "last.pt", {**finished, "sft_sha256": hashlib.sha256(b"model A").hexdigest()}
    )
    stub_run = dataclasses_replace(run, script="stub.py", args=("--marks", str(tmp / "marks")))
    with pytest.raises(SystemExit, match="started from another SFT checkpoint"):
        run_recipes([stub_run], data=tmp, recipes_dir=recipes)
    # the run of model B itself is reused
    save_checkpoint(
        run_dir / "checkpoints" / "last.pt", {**finished, "sft_sha256": hashlib.sha256(b"model B").hexdigest()}
    )
    assert run_recipes([stub_run], data=tmp, recipes_dir=recipes) == {"grp/multi": 0.0}
    assert run.parent == sft
