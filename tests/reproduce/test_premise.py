"""DIAL's premise from SFT checkpoints (dial_trl/reproduce/premise.py): inputs that do not make a premise."""

import pytest


@pytest.mark.slow  # two smoke SFT runs
def test_checkpoints_in_the_wrong_roles_or_of_other_data_are_refused(tmp_path, smoke_sft_pair):
    """tools/premise.py printed full tables for an intent and an ordinary model swapped, and for an ordinary model
    of another benchmark; each is now refused naming the checkpoint."""
    import shutil

    from dial_trl.reproduce.cache import EvalCache
    from dial_trl.reproduce.premise import measure_premise
    from dial_trl.runtime.checkpoint import load_checkpoint, save_checkpoint

    intent, ordinary = smoke_sft_pair
    cache = EvalCache(tmp_path / "cache")
    with pytest.raises(ValueError, match="roles are swapped"):
        measure_premise([ordinary], [intent], cache, n=16, num_steps=2)
    other = tmp_path / "other.pt"
    shutil.copy(ordinary, other)
    payload = load_checkpoint(other)
    payload["dataset_hash"] = "0123456789abcdef"
    save_checkpoint(other, payload)
    with pytest.raises(ValueError, match="different data"):
        measure_premise([intent], [other], cache, n=16, num_steps=2)
    result = measure_premise([intent], [ordinary], cache, n=16, num_steps=2)  # the right roles: a premise
    assert result["n"] == 16 and len(result["seeds"]) == 1
