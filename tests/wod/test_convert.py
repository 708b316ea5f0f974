"""WOD-E2E path: TFRecord framing, our proto subset, conversion to LeRobot, recipes on converted data,
submissions. All records are synthetic, made here with our proto."""

import json
import random
import signal
from pathlib import Path

import pytest
import torch

from dial_trl import keys
from dial_trl.data import load_benchmark, load_frames
from dial_trl.intents import label_intents
from dial_trl.wod.convert import ConvertOptions, camera_key, convert_wod_e2e, write_benchmark_meta
from dial_trl.wod.proto import CAMERA_NAMES
from dial_trl.wod.synthetic import FUTURE_T, make_record, straight
from dial_trl.wod.tfrecord import TFRecordError, crc32c, crc32c_python, iter_records, write_records

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    """Three sequences x 4 frames, shuffled across two shards; val raters with the real data's quirks."""
    d = tmp_path_factory.mktemp("wod")
    recs = []
    for s, seq in enumerate(["seqB", "seqA", "seqC"]):
        for i in range(4):
            if i == 0:
                raters = [(straight(8), 9.0), (straight(8, n=12), 6.0), (straight(8, y=4), -1.0)]  # short + unrated
            elif i == 1:
                raters = []  # no raters
            elif i == 2:
                raters = [(straight(8), -1.0)]  # only unrated
            else:
                raters = [(straight(6 + s), 8.0), (straight(8, y=3.5), 4.0)]
            recs.append(make_record(seq, i, raters, speed=6.0 + s))
    random.Random(0).shuffle(recs)
    write_records(d / "val.tfrecord-00000", recs[:7])
    write_records(d / "val.tfrecord-00001", recs[7:])
    return sorted(d.glob("val.tfrecord-*"))


def test_crc32c_matches_the_reference_vector_and_python():
    assert crc32c(b"123456789") == 0xE3069283 == crc32c_python(b"123456789")
    data = bytes(range(256)) * 3
    assert crc32c(data) == crc32c_python(data)


def test_records_round_trip_and_corruption_is_located(shards, tmp_path):
    records = [r for s in shards for _, r in iter_records(s)]
    assert len(records) == 12
    raw = bytearray(shards[0].read_bytes())
    offsets = [o for o, _ in iter_records(shards[0])]
    bad = tmp_path / "bad.tfrecord"
    raw[offsets[2] + 20] ^= 0xFF  # a byte inside record 2's data
    bad.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError, match=f"bad.tfrecord: data CRC mismatch at byte offset {offsets[2]}"):
        list(iter_records(bad))
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(shards[0].read_bytes()[: offsets[3] + 30])
    with pytest.raises(TFRecordError, match=f"cut.tfrecord: truncated record at byte offset {offsets[3]}"):
        list(iter_records(cut))


@pytest.fixture(scope="module")
def converted8(tmp_path_factory):
    """The three sequences of ``shards`` (4 frames each, rated) with all eight WOD-E2E cameras, at 24 x 32."""
    d = tmp_path_factory.mktemp("wod8")
    raters = [(straight(8), 8.0), (straight(8, y=3.5), 4.0)]
    recs = [make_record(seq, i, raters, cameras=range(1, 9)) for seq in ("seqA", "seqB", "seqC") for i in range(4)]
    write_records(d / "val.tfrecord-00000", recs)
    root, cams = d / "out", tuple(CAMERA_NAMES)
    for split in ("train", "val"):
        convert_wod_e2e([d / "val.tfrecord-00000"], root / split, ConvertOptions(split, cams, (24, 32)))
    write_benchmark_meta(root)
    return root


@pytest.fixture(scope="module")
def converted(shards, tmp_path_factory):
    root = tmp_path_factory.mktemp("wod_out")
    cams = ("FRONT", "FRONT_LEFT")
    train = convert_wod_e2e(shards, root / "train", ConvertOptions("train", cams, (24, 32), sequences_per_part=2))
    val = convert_wod_e2e(shards, root / "val", ConvertOptions("val", cams, (24, 32), sequences_per_part=2))
    write_benchmark_meta(root)
    return root, train, val


def test_converted_data_edited_after_conversion_is_refused(converted, tmp_path):
    """write_benchmark_meta wrote no file manifest: GRPO and an SFT resume trained on an edited parquet (rc 0).
    Converted builds now record every data file's sha256, and the verifying loader names the edited one."""
    import shutil

    from dial_trl.data import DatasetError
    from dial_trl.runtime.datasets import ensure_benchmark

    root, _, _ = converted
    copy = tmp_path / "wod"
    shutil.copytree(root, copy)
    ensure_benchmark(copy, build_missing=False)  # intact: loads
    target = sorted((copy / "val").rglob("*.parquet"))[0]
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x01  # still a readable parquet file: only the manifest can tell
    target.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="differ from what the build wrote"):
        ensure_benchmark(copy, build_missing=False)


def test_conversion_groups_shuffled_frames_into_time_ordered_episodes(converted):
    root, train, _ = converted
    assert train.records == 12 and train.sequences == 3 and train.frames_written == 12
    seqs = json.loads((root / "train" / "meta" / "dial_sequences.json").read_text())
    assert [s["sequence_id"] for s in seqs] == ["seqA", "seqB", "seqC"]
    assert seqs[1]["frame_names"] == [f"seqB-{i:03d}" for i in range(4)]
    table = load_frames(root / "train")
    f = table.frames
    assert f[keys.STATE].shape == (12, 16, 6) and f[keys.ACTION].shape == (12, 20, 2)
    assert f["observation.images.front"].shape == (12, 3, 24, 32)
    # seqB was written with speed 6 m/s: init speed, ego-frame future and the labeler agree
    b = torch.tensor([s == "seqB" for s in table.frame_sequence_ids()])
    assert torch.allclose(f[keys.INIT_SPEED][b], torch.full((4, 1), 6.0))
    assert torch.allclose(f[keys.ACTION][b][0, :, 0], torch.tensor(6.0 * FUTURE_T, dtype=torch.float32))
    assert torch.equal(f[keys.INTENT].reshape(-1), label_intents(f[keys.ACTION], f[keys.INIT_SPEED].reshape(-1)))
    red = f["observation.images.front"][0].float().mean(dim=(1, 2))
    assert red[0] > 150 and red[1] < 60  # FRONT was red, FRONT_LEFT green
    cams = json.loads((root / "train" / "meta" / "dial_cameras.json").read_text())
    assert set(cams) == {"FRONT", "FRONT_LEFT"} and len(cams["FRONT"]["extrinsic"]) == 16


def test_val_raters_are_padded_and_invalid_frames_counted(converted):
    root, _, val = converted
    assert val.frames_without_raters == 6  # per sequence: one frame without raters, one with only unrated
    assert val.unrated_rater_trajectories == 6  # one in frame 0 and one in frame 2 of each sequence
    pool = load_frames(root / "val").frames
    assert pool.batch_size[0] == 6
    assert ((pool[keys.RATER_SCORES] >= 0) & (pool[keys.RATER_SCORES] <= 10)).all()
    first = pool[0]  # seqA frame 0: raters (9, 6 short) padded by repeating the last
    assert first[keys.RATER_SCORES].tolist() == [9.0, 6.0, 6.0]
    short = first[keys.RATER_TRAJECTORIES][1]
    assert torch.allclose(short[12:], short[11].expand(8, 2))
    card = (root / "val" / "README.md").read_text()
    assert "| frames dropped: no rated rater trajectory (val) | 6 |" in card
    import yaml

    front = yaml.safe_load(card.split("---\n")[1])  # the data keeps the Waymo Open Dataset's license terms
    assert (front["license"], front["license_name"]) == ("other", "waymo-open-dataset-license")
    assert json.loads((root / "val" / "meta" / "info.json").read_text())["robot_type"] == "ego_car"


def test_recipes_run_unchanged_on_a_converted_dataset(converted, tmp_path, load_recipe):
    root, _, _ = converted
    bench = load_benchmark(root, ("observation.images.front", "observation.images.front_left"))
    assert bench.pool.frames.batch_size[0] == 6

    old = signal.getsignal(signal.SIGINT)
    cams = ["observation.images.front", "observation.images.front_left"]
    ckpt = load_recipe("sft").main(
        [
            "--preset",
            "smoke",
            "--data.dataset",
            str(root),
            "--data.image_keys",
            *cams,
            "--run.dir",
            str(tmp_path / "sft"),
            "--run.wandb",
            "false",
            "--optim.steps",
            "4",
            "--eval.every",
            "2",
            "--optim.batch_size",
            "4",
        ]
    )
    best = load_recipe("grpo_multi_intent").main(
        [
            "--preset",
            "smoke",
            "--init.sft_checkpoint",
            str(ckpt),
            "--run.dir",
            str(tmp_path / "grpo"),
            "--run.wandb",
            "false",
            "--optim.iterations",
            "2",
            "--groups.scenes_per_batch",
            "1",
        ]
    )
    signal.signal(signal.SIGINT, old)
    assert best.exists()


def test_interrupted_conversion_resumes_from_the_index_and_finished_parts(shards, tmp_path, monkeypatch):
    import dial_trl.wod.convert as conv

    opts = ConvertOptions("train", ("FRONT",), (24, 32), sequences_per_part=1)
    real = conv._write_part
    calls = {"n": 0}

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(conv, "_write_part", flaky)
    out = tmp_path / "train"
    with pytest.raises(KeyboardInterrupt):
        convert_wod_e2e(shards, out, opts)
    parts = tmp_path / "train.parts"
    assert (parts / "index.json").exists() and (parts / "part-00000" / "meta" / "part_sequences.json").exists()
    assert not (parts / "part-00001").exists() and not out.exists()
    monkeypatch.setattr(conv, "build_index", lambda *a, **k: pytest.fail("the index must be reused"))
    monkeypatch.setattr(conv, "_write_part", real)
    stats = convert_wod_e2e(shards, out, opts)
    assert stats.frames_written == 12 and not parts.exists()
    ids = [s["sequence_id"] for s in json.loads((out / "meta" / "dial_sequences.json").read_text())]
    assert ids == ["seqA", "seqB", "seqC"]
    with pytest.raises(FileExistsError):
        convert_wod_e2e(shards, out, opts)


def test_user_files_named_like_the_converters_own_are_never_removed(shards, tmp_path):
    """val.tmp/{meta/info.json, data/chunk-000/*.parquet} counted as the converter's own names and were deleted, and
    so was val.parts/part-notes/todo.txt (any part-* counted). Only what the converter marked as its own is removed:
    an interrupted merge of its own is redone."""
    opts = ConvertOptions("val", ("FRONT",), (24, 32), sequences_per_part=2)
    user = tmp_path / "user"
    for name in ("val.tmp/meta/info.json", "val.tmp/data/chunk-000/file-000.parquet"):
        (user / name).parent.mkdir(parents=True, exist_ok=True)
        (user / name).write_text("mine")
    with pytest.raises(FileExistsError, match="not made by the converter"):
        convert_wod_e2e(shards, user / "val", opts)
    assert (user / "val.tmp/meta/info.json").read_text() == "mine"
    assert (user / "val.tmp/data/chunk-000/file-000.parquet").read_text() == "mine"
    notes = tmp_path / "notes"
    (notes / "val.parts" / "part-notes").mkdir(parents=True)
    (notes / "val.parts" / "part-notes" / "todo.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="part-notes"):
        convert_wod_e2e(shards, notes / "val", opts)
    assert (notes / "val.parts" / "part-notes" / "todo.txt").read_text() == "mine"
    # the converter's own interrupted merge (its marker beside it) is removed and redone
    own = tmp_path / "own"
    (own / "val.tmp" / "meta").mkdir(parents=True)
    (own / "val.tmp" / "meta" / "half.json").write_text("{}")
    (own / ".val.tmp.dial_trl").write_text("made by dial_trl.wod.convert")
    convert_wod_e2e(shards, own / "val", opts)
    assert sorted(p.name for p in own.iterdir()) == ["val"]


def test_the_converter_never_touches_paths_it_did_not_create(shards, tmp_path):
    """It deleted sibling folders <out>.tmp / <out>.parts holding a user's files, and with a non-empty foreign
    --out it converted first, then failed with a traceback, leaving .tmp/.parts behind."""
    opts = ConvertOptions("train", ("FRONT",), (24, 32), sequences_per_part=2)
    for sibling in ("train.tmp", "train.parts"):
        root = tmp_path / sibling.replace(".", "-")
        (root / sibling).mkdir(parents=True)
        (root / sibling / "notes.txt").write_text("mine")
        with pytest.raises(FileExistsError, match="notes.txt"):
            convert_wod_e2e(shards, root / "train", opts)
        assert (root / sibling / "notes.txt").read_text() == "mine"
        assert sorted(p.name for p in root.iterdir()) == [sibling]
    foreign = tmp_path / "foreign"
    (foreign / "train").mkdir(parents=True)
    (foreign / "train" / "data.csv").write_text("1,2")
    with pytest.raises(FileExistsError, match="data.csv"):
        convert_wod_e2e(shards, foreign / "train", opts)
    assert sorted(p.name for p in foreign.iterdir()) == ["train"]  # nothing converted, no .tmp / .parts left


TINY_DINOV2 = "{hidden_size: 32, num_hidden_layers: 2, num_attention_heads: 2, image_size: 32, patch_size: 16}"


@pytest.mark.slow
@pytest.mark.parametrize(
    "encoder",
    [
        ["--model.encoder.backend", "torchvision:resnet18", "--model.encoder.mode", "frozen"],
        ["--model.encoder.backend", "hf:dinov2", "--model.encoder.mode", "lora", "--model.encoder.config", TINY_DINOV2],
        ["--model.encoder.backend", "torchvision:resnet18", "--model.encoder.mode", "frozen"]
        + ["--model.encoder.cache_dir", "{features}"],
    ],
    ids=["torchvision-frozen", "hf-lora", "torchvision-frozen-cached"],
)
def test_sft_then_grpo_with_a_pretrained_backbone_on_a_converted_dataset(converted8, tmp_path, load_recipe, encoder):
    """Camera backbones end to end on converted WOD-E2E (all eight cameras, 24 x 32): SFT, then GRPO from its
    checkpoint, which rebuilds the backbone from the checkpoint alone."""
    pytest.importorskip("transformers" if "hf:dinov2" in encoder else "torchvision")
    root = converted8
    features = tmp_path / "features"
    encoder = [a.replace("{features}", str(features)) for a in encoder]
    old = signal.getsignal(signal.SIGINT)
    cams = [camera_key(c) for c in CAMERA_NAMES]
    assert len(cams) == 8
    common = ["--run.wandb", "false", "--run.threads", "1"]
    ckpt = load_recipe("sft").main(
        ["--preset", "smoke", "--data.dataset", str(root), "--data.image_keys", *cams, *encoder]
        + ["--run.dir", str(tmp_path / "sft"), "--optim.steps", "2", "--eval.every", "2", "--optim.batch_size", "4"]
        + common
    )
    cached = sorted(features.rglob("*.npz")) if features.exists() else []  # what the SFT run encoded
    best = load_recipe("grpo_multi_intent").main(
        ["--preset", "smoke", "--init.sft_checkpoint", str(ckpt), "--run.dir", str(tmp_path / "grpo")]
        + ["--optim.iterations", "1", "--groups.scenes_per_batch", "1"]
        + common
    )
    signal.signal(signal.SIGINT, old)
    assert best.exists()
    if "--model.encoder.cache_dir" in encoder:
        # every camera frame the SFT run's evaluation encoded is on disk once, and GRPO (rollouts, replays under the
        # weights and the frozen reference, evaluation) encoded nothing new: its pool frames are the same frames
        assert cached and len({p.stem for p in cached}) == len(cached)
        assert sorted(features.rglob("*.npz")) == cached
        from dial_trl.runtime.policy_io import policy_from_checkpoint

        policy, payload = policy_from_checkpoint(best)  # GRPO's policy reads the same cache
        assert payload["model_config"]["image_encoder"]["cache_dir"] == str(features)
        assert all(e.cache is not None and e.cache.root == features for e in policy.encoder.images.values())
