"""The shipped policies act as they did: a few actions pinned on fixed states.

The actions were computed with the policy code as it stood before the deployable actor
lost its experiment shapes (residual, signed 8-head, mode body); on that machine the
code after the change gives them back bit for bit. The check allows 1e-6 (a float32
matmul summed in another order by another CPU's BLAS kernel moves the last bits), far
below what any change of the network's arithmetic moves: which motion mode the
hierarchical policy commits to (the exact zeros) must match exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.policy import DEFAULT_POLICY
from services.policy.networks import Policy

PINNED = {  # float.hex of each action, one state per line (the one-observation path the service runs)
    "trained": """
        0x1.6593fe0000000p-3 -0x0.0p+0 0x1.ce8afc0000000p-3 ;
        0x1.5366b40000000p-1 0x0.0p+0 -0x1.76cb920000000p-2 ;
        0x1.13a6360000000p-2 -0x0.0p+0 -0x1.5c649e0000000p-3 ;
        0x1.5f6fd00000000p-1 0x1.9d9bae0000000p-1 0x0.0p+0 ;
        -0x1.bdcea20000000p-3 0x0.0p+0 -0x1.f192f20000000p-3 ;
        0x1.b28b0c0000000p-2 0x0.0p+0 -0x1.99702e0000000p-3 ;
    """,
    "trained_pure": """
        0x1.0027500000000p-1 -0x1.00fbac0000000p-1 0x1.2e28220000000p-3 -0x1.8e90f80000000p-2
          0x1.f8f35e0000000p-2 0x1.1bd4de0000000p-2 -0x1.375c6c0000000p-4 0x1.2b2f580000000p-2 ;
        0x1.d99a6e0000000p-3 0x1.d0cd280000000p-2 0x1.5a4da60000000p-3 0x1.19f1f20000000p-1
          -0x1.dbda980000000p-6 0x1.53535a0000000p-2 -0x1.246f340000000p-1 -0x1.bc7b260000000p-2 ;
        -0x1.f87ce80000000p-3 -0x1.ba63d60000000p-3 -0x1.a0f7000000000p-2 -0x1.0788380000000p-2
          0x1.30ef680000000p-2 0x1.6ff7000000000p-4 -0x1.80fe940000000p-4 0x1.7881940000000p-3 ;
        0x1.b9557a0000000p-3 0x1.0050480000000p-3 0x1.6cc2fc0000000p-2 0x1.f886b00000000p-4
          0x1.8948c80000000p-2 -0x1.4aed340000000p-5 -0x1.dd84cc0000000p-3 0x1.cb187a0000000p-5 ;
        0x1.7b17e00000000p-4 0x1.648d1e0000000p-3 0x1.2a7d1a0000000p-4 0x1.00087c0000000p-2
          0x1.7cb5de0000000p-2 -0x1.f380d80000000p-6 -0x1.b8455a0000000p-2 -0x1.6fcf480000000p-4 ;
        0x1.76ac5e0000000p-2 -0x1.41b70a0000000p-2 -0x1.f949b60000000p-3 -0x1.1c4a000000000p-1
          0x1.083eb80000000p-1 -0x1.b0d0200000000p-2 0x1.3794640000000p-3 0x1.80d5d80000000p-3 ;
    """,
}


def states(n_obs: int) -> np.ndarray:
    """Six fixed states: uniform in [-1, 1], the 36 sectors in [0, 1]."""
    x = np.random.default_rng(29).uniform(-1.0, 1.0, (6, n_obs)).astype(np.float32)
    x[:, :36] = np.abs(x[:, :36])
    return x


@pytest.mark.parametrize("name", sorted(PINNED))
def test_the_shipped_policy_gives_its_pinned_actions(name):
    pol = Policy.load(DEFAULT_POLICY.parent / name)
    want = np.array([[float.fromhex(h) for h in row.split()] for row in PINNED[name].split(";")[:-1]], dtype=np.float32)
    x = states(pol.obs_dim)
    got = np.stack([pol.act(r) for r in x])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got == 0, want == 0)  # the committed motion mode (hierarchical)
    np.testing.assert_allclose(pol.act(x), want, rtol=0, atol=1e-5)  # the batched path (several robots)


def test_the_shipped_policys_shape():
    meta = Policy.load(DEFAULT_POLICY).meta
    assert (meta["obs_dim"], meta["act_dim"], meta["hidden"], meta["modes"], meta["action_mode"]) == \
        (48, 3, 512, 4, "hierarchical")
