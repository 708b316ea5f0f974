"""The scene env: specs, rewards and the scene order (DIAL §3.2)."""

import torch
from torchrl.envs.utils import check_env_specs

from dial_trl import keys
from dial_trl.envs.scene_bandit import SceneBanditEnv
from dial_trl.rewards.rfs import rater_feedback_score, shaped_rfs


# ---------------------------------------------------------------- env and collector
def test_env_specs_and_rewards(pool):
    env = SceneBanditEnv(pool, num_scenes=3, group_size=4)
    check_env_specs(env)
    td = env.reset()
    assert td.batch_size == (3, 4) and (td[keys.GROUP_ID] == td[keys.GROUP_ID][:, :1]).all()
    td["action"] = td[keys.RATER_TRAJECTORIES][:, :, 1]
    out = env.step(td)["next"]
    r, y, v = td[keys.RATER_TRAJECTORIES][:, 0], td[keys.RATER_SCORES][:, 0], td[keys.INIT_SPEED][:, 0, 0]
    want = shaped_rfs(td["action"], r, y, v).score
    assert torch.allclose(out[keys.REWARD].squeeze(-1), want)
    assert torch.allclose(out["rfs"].squeeze(-1), rater_feedback_score(td["action"], r, y, v).score)


def test_env_draws_every_scene_once_per_epoch(pool):
    n = pool.batch_size[0]
    env = SceneBanditEnv(pool, num_scenes=2, group_size=1, seed=3)
    seen = torch.cat([env.reset()["scene.index"][:, 0, 0] for _ in range(n // 2)])
    assert sorted(seen.tolist()) == list(range(n))
