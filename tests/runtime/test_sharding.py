"""dial_trl.runtime.sharding: each rank's slice of the SFT batch carries the randomness one process would have drawn
for those frames, so the ranks' mean gradient is the one-process gradient."""

import torch
from tensordict import TensorDict

from dial_trl import keys
from dial_trl.objectives import FlowMatchingLoss
from dial_trl.policy import FlowPolicy, Normalizer
from dial_trl.runtime.sharding import global_slice


def batch(n=6):
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            keys.STATE: torch.randn(n, 16, 6, generator=g),
            keys.INIT_SPEED: torch.rand(n, 1, generator=g) * 10,
            keys.ROUTE: torch.zeros(n, 1, dtype=torch.long),
            keys.BEV: torch.zeros(n, 3, 64, 64, dtype=torch.uint8),
            keys.ACTION: torch.randn(n, 20, 2, generator=g),
            keys.INTENT: torch.randint(0, 8, (n, 1), generator=g),
            keys.COUNTERFACTUAL: torch.tensor([False, True, False, False, True, False]),
        },
        [n],
    )


def test_the_ranks_slices_hold_the_one_process_randomness_and_share_the_intent_denominator():
    torch.manual_seed(0)
    policy = FlowPolicy(Normalizer.identity(), dim=32, encoder_depth=1, head_depth=1, heads=2, conditioning="additive")
    loss_fn = FlowMatchingLoss(policy)
    torch.manual_seed(5)
    t, noise, drop_u = loss_fn.draw_randomness(6)  # what one process draws for the global batch
    parts = []
    for rank in (0, 1):
        torch.manual_seed(5)  # every rank draws the global batch's randomness from the same state
        parts.append(global_slice(batch(), loss_fn, slice(3 * rank, 3 * rank + 3), 2))
    assert torch.equal(torch.cat([p[keys.FLOW_TIME] for p in parts]), t)
    assert torch.equal(torch.cat([p[keys.FLOW_NOISE] for p in parts]), noise)
    assert torch.equal(torch.cat([p[keys.FLOW_DROP_UNIFORM] for p in parts]), drop_u)
    # 4 logged frames over 2 ranks: each rank divides its intent loss by 2, so the ranks' mean is the global mean
    assert all(torch.equal(p[keys.FLOW_INTENT_DENOMINATOR], torch.full((3,), 2.0)) for p in parts)
    assert torch.equal(parts[1][keys.ACTION], batch()[3:][keys.ACTION])
