"""W&B logging: every step reaches the offline run's history, WANDB_MODE is honoured, the run id
survives a resume. The offline ``.wandb`` file is read back with a small reader of its LevelDB-style log format,
in tests/conftest.py (records are ``wandb_internal_pb2.Record`` protobufs)."""

import json
import os
import subprocess
import sys

import pytest

from dial_trl.runtime.metric_log import MetricLogger


def offline_process(script: str, *args) -> None:
    """Run ``script`` (python -c) with ``args`` in a fresh interpreter with W&B offline; it must succeed."""
    env = {**os.environ, "WANDB_MODE": "offline"}
    done = subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]


def test_offline_history_has_every_logged_step(tmp_path, wandb_history, wandb_records):
    # The logger runs in a fresh interpreter, as in a recipe process. In the pytest process, after the default
    # tier's other tests, it twice (of three fresh-clone runs, both under load) left a complete offline file
    # (header … history × 8 … exit) from which no history row with these keys was read back; not reproduced alone,
    # under load, or in ten other full runs, and not explained.
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from dial_trl.runtime.metric_log import MetricLogger\n"
        "log = MetricLogger(Path(sys.argv[1]), 't', {'lr': 1e-3}, use_wandb=True)\n"
        "assert log.mode == 'offline', log.mode\n"
        "for step in range(1, 8):\n"
        "    log.log(step, {'losses/flow': 1.0 / step, 'charts/lr': 0.1 * step})\n"
        "log.log(7, {'eval/rfs': 8.5})\n"
        "log.close(summary={'final/rfs': 8.5})\n"
    )
    offline_process(script, tmp_path)
    rows = wandb_history(tmp_path)
    flow = [r for r in rows if "losses/flow" in r]
    files = {str(f.relative_to(tmp_path)): f.stat().st_size for f in sorted(tmp_path.rglob("*")) if f.is_file()}
    kinds = [
        r.WhichOneof("record_type") for f in tmp_path.glob("wandb/offline-run-*/run-*.wandb") for r in wandb_records(f)
    ]
    assert flow, f"no history rows with losses/flow; rows {rows}; files {files}; records {kinds}"
    assert [r["losses/flow"] for r in flow] == pytest.approx([1.0 / s for s in range(1, 8)])
    assert [r["_step"] for r in flow] == list(range(1, 8))  # W&B's step axis is the run's step
    assert [r.get("eval/rfs") for r in flow] == [None] * 6 + [8.5]  # a second log at step 7 joins its row
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 8


def test_a_resumed_run_continues_the_same_wandb_run_and_its_step_axis(tmp_path, wandb_history, wandb_records):
    """Each resume was a new W&B run history whose ``_step`` restarted at 0. Two segments in fresh interpreters,
    as a killed and a resumed recipe: the second resumes at step 3 (the first had logged to 5 before the kill)."""
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from dial_trl.runtime.metric_log import MetricLogger\n"
        "first, last = int(sys.argv[2]), int(sys.argv[3])\n"
        "log = MetricLogger(Path(sys.argv[1]), 't', {'lr': 1e-3}, use_wandb=True,\n"
        "                   resumed_at=None if first == 1 else first - 1)\n"
        "for step in range(first, last + 1):\n"
        "    log.log(step, {'losses/flow': 10.0 * step})\n"
        "log.close()\n"
    )
    for first, last in ((1, 5), (4, 6)):
        offline_process(script, tmp_path, first, last)
    segments = sorted(tmp_path.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(segments) == 2
    runs = [[r.run for r in wandb_records(f) if r.WhichOneof("record_type") == "run"] for f in segments]
    ids = {run.run_id for segment in runs for run in segment}
    assert ids == {(tmp_path / "wandb_id").read_text().strip()}  # one W&B run
    rows = [[r for r in wandb_history(f) if "losses/flow" in r] for f in segments]  # per segment, in file order
    # the resumed segment first logs again the rows it kept (up to step 3), then continues
    assert [[r["_step"] for r in segment] for segment in rows] == [[1, 2, 3, 4, 5], [1, 2, 3, 4, 5, 6]]
    assert {r["_step"]: r["losses/flow"] for segment in rows for r in segment} == {s: 10.0 * s for s in range(1, 7)}

    def config_updates(path):
        records = [r for r in wandb_records(path) if r.WhichOneof("record_type") == "config"]
        return {item.key: json.loads(item.value_json) for r in records for item in r.config.update}

    assert config_updates(segments[1]).get("resumed_at_step") == 3
    assert "resumed_at_step" not in config_updates(segments[0])


def test_a_segment_killed_before_wandb_flushed_loses_no_history_row(tmp_path, wandb_history):
    """W&B buffers its offline file: a segment SIGKILLed before a flush left a ``.wandb`` with its header only, and
    the synced history started at the resumed step while metrics.jsonl had every row. The lost file is modelled
    by deleting the first segment's offline folder (what the kill leaves of its rows)."""
    import shutil

    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from dial_trl.runtime.metric_log import MetricLogger\n"
        "first, last = int(sys.argv[2]), int(sys.argv[3])\n"
        "log = MetricLogger(Path(sys.argv[1]), 't', {}, use_wandb=True, resumed_at=None if first == 1 else first - 1)\n"
        "for step in range(first, last + 1):\n"
        "    log.log(step, {'losses/flow': 10.0 * step})\n"
        "log.close()\n"
    )
    offline_process(script, tmp_path, 1, 6)
    for folder in (tmp_path / "wandb").glob("offline-run-*"):
        shutil.rmtree(folder)  # the killed segment's rows never reached its file
    offline_process(script, tmp_path, 7, 8)
    steps = sorted({r["_step"] for r in wandb_history(tmp_path) if "losses/flow" in r})
    kept = [json.loads(line)["step"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert steps == kept == list(range(1, 9))


def test_the_logger_leaves_the_process_environment_as_it_was_and_names_the_job(tmp_path, wandb_records):
    """torchrl's offline switch once left WANDB_MODE=dryrun, and the logger WANDB_SILENT=true, set for the whole
    process; an SFT and a GRPO run of one name were both called by it in W&B."""
    script = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "from dial_trl.runtime.metric_log import MetricLogger\n"
        "log = MetricLogger(Path(sys.argv[1]), 'grpo-smoke', {}, use_wandb=True, job_type='grpo')\n"
        "log.log(1, {'x': 1.0})\n"
        "log.close()\n"
        "print(log.mode, os.environ.get('WANDB_MODE'), os.environ.get('WANDB_SILENT'))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("WANDB_MODE", "WANDB_SILENT")}
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["offline", "None", "None"]
    (segment,) = tmp_path.glob("wandb/offline-run-*/run-*.wandb")
    (run,) = [r.run for r in wandb_records(segment) if r.WhichOneof("record_type") == "run"]
    assert (run.job_type, run.display_name) == ("grpo", "grpo-smoke")


def test_wandb_mode_online_is_honoured_and_the_id_is_kept(tmp_path, monkeypatch):
    import types

    import torchrl.record.loggers as loggers

    made = []

    class Recorder:
        def __init__(self, **kwargs):
            made.append(kwargs)
            self.experiment = types.SimpleNamespace(config=types.SimpleNamespace(update=lambda *a, **k: None))

        def log_metrics(self, *args, **kwargs):
            pass

    monkeypatch.setattr(loggers, "WandbLogger", Recorder)
    monkeypatch.setenv("WANDB_MODE", "online")
    log = MetricLogger(tmp_path, "t", {}, project="p", entity="team", group="g", tags=("a", "b"))
    assert log.mode == "online" and made[-1]["mode"] == "online"
    assert (made[-1]["project"], made[-1]["entity"], made[-1]["group"], made[-1]["tags"]) == (
        "p",
        "team",
        "g",
        ["a", "b"],
    )
    monkeypatch.delenv("WANDB_MODE")
    MetricLogger(tmp_path, "t", {}, resumed_at=3)
    assert made[-1]["mode"] == "offline" and made[-1]["id"] == made[0]["id"]  # a resume continues the same run
    # a fresh start in the directory of a segment killed before its first checkpoint is another training: it got
    # the killed segment's id, so two trainings' offline segments shared one W&B run
    MetricLogger(tmp_path, "t", {"lr": 2e-3})
    assert made[-1]["id"] != made[0]["id"]
    assert all(m["offline"] is False for m in made)  # torchrl's switch would set WANDB_MODE for the process
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert MetricLogger(tmp_path, "t", {}).wandb is None


def test_figures_are_logged_as_images(tmp_path, wandb_history):
    # In a fresh interpreter, as a recipe logs (see the first test: in the pytest process, after other W&B tests,
    # an offline run once held no history row it had logged).
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "curve.png")
    plt.close(fig)
    (tmp_path / "run").mkdir()
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from dial_trl.runtime.metric_log import MetricLogger\n"
        "log = MetricLogger(Path(sys.argv[1]) / 'run', 't', {}, use_wandb=True)\n"
        "log.log_images(3, {'report/curve': Path(sys.argv[1]) / 'curve.png'}, captions={'report/curve': 'a line'})\n"
        "log.close()\n"
    )
    offline_process(script, tmp_path)
    rows = [r for r in wandb_history(tmp_path / "run") if "report/curve/_type" in r]  # nested: <key>/<field>
    assert len(rows) == 1 and rows[0]["report/curve/_type"] == "image-file"
    assert rows[0]["report/curve/caption"] == "a line" and rows[0]["_step"] == 3
    assert json.loads((tmp_path / "run" / "metrics.jsonl").read_text())["images"] == {
        "report/curve": str(tmp_path / "curve.png")
    }


def test_a_half_written_last_metrics_line_is_dropped_and_a_damaged_middle_line_named(tmp_path):
    """A full disk (or a kill) while logging left half a JSON line; reading the metrics then raised JSONDecodeError
    on every resume."""
    from dial_trl.runtime.metric_log import read_metrics, truncate_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "a": 1.0}\n{"step": 2, "a": 2.0}\n{"step": 3, "a"')
    assert read_metrics(tmp_path) == [{"step": 1, "a": 1.0}, {"step": 2, "a": 2.0}]
    truncate_metrics(tmp_path, 2)
    assert path.read_text() == '{"step": 1, "a": 1.0}\n{"step": 2, "a": 2.0}\n'
    path.write_text('{"step": 1, "a": 1.0}\n{"step": 2, "a\n{"step": 3, "a": 3.0}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_metrics(tmp_path)
