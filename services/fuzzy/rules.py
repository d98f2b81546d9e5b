"""The method's two-level Mamdani rule base (Wang et al., mode selection tables).

First level, M1 from R_turn (rows) and A_offset (columns):

    |    | AZ | AR | AU | AL |
    | RI | SM | OM | OM | LM |
    | RU | RM | SM | SM | RM |
    | RR | SM | SM | SM | SM |

Second level, M from E_ratio (rows) and M1 (columns):

    |    | SM | OM | LM | RM |
    | RL | SM | OM | SM | RM |
    | TL | OM | OM | LM | LM |

Mamdani inference with min for AND and max for OR:

    mu_M1(m) = max_{(r, a) -> m} min(mu_R(r), mu_A(a))
    mu_M(m)  = max_{(e, m1) -> m} min(mu_E(e), mu_M1(m1))

and mean-of-maximum defuzzification over the discrete mode universe (ties go to the
first mode in SM, OM, LM, RM order).
"""

from __future__ import annotations

from services.common.kinematics import Mode

R_SETS = ("RU", "RR", "RI")
A_SETS = ("AZ", "AR", "AU", "AL")
E_SETS = ("RL", "TL")

FIRST_LEVEL: dict[str, dict[str, Mode]] = {
    "RI": {"AZ": Mode.SM, "AR": Mode.OM, "AU": Mode.OM, "AL": Mode.LM},
    "RU": {"AZ": Mode.RM, "AR": Mode.SM, "AU": Mode.SM, "AL": Mode.RM},
    "RR": {"AZ": Mode.SM, "AR": Mode.SM, "AU": Mode.SM, "AL": Mode.SM},
}

SECOND_LEVEL: dict[str, dict[Mode, Mode]] = {
    "RL": {Mode.SM: Mode.SM, Mode.OM: Mode.OM, Mode.LM: Mode.SM, Mode.RM: Mode.RM},
    "TL": {Mode.SM: Mode.OM, Mode.OM: Mode.OM, Mode.LM: Mode.LM, Mode.RM: Mode.LM},
}


def first_level_rules() -> list[tuple[str, str, Mode]]:
    """(R set, A set, M1) for every cell of the first table."""
    return [(r, a, m) for r, row in FIRST_LEVEL.items() for a, m in row.items()]


def second_level_rules() -> list[tuple[str, Mode, Mode]]:
    """(E set, M1, M) for every cell of the second table."""
    return [(e, m1, m) for e, row in SECOND_LEVEL.items() for m1, m in row.items()]


def flattened_rules() -> list[tuple[str, str, str, Mode]]:
    """The equivalent single-level rule base (R, A, E) -> M.

    min distributes over max, so max_e min(mu_E, max_{r,a} min(mu_R, mu_A)) equals
    max_{r,a,e} min(mu_R, mu_A, mu_E): 24 rules, used by the scikit-fuzzy peer.
    """
    return [
        (r, a, e, SECOND_LEVEL[e][m1]) for r, a, m1 in first_level_rules() for e in E_SETS
    ]
