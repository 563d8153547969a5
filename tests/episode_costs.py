"""What the episode tests measure about the optimiser: the believed keypoint cost it reached."""

import numpy as np


def believed_costs(summary: dict, optim) -> tuple[float, float]:
    """``(after, no_motion)``: the believed keypoint cost ``w_pos c_pos + w_ori c_ori`` of C_sparse at
    the episode's end, and the agent's own estimate at the first interaction stage of the cost of
    not moving (``keypoint_cost_no_motion``). ``after`` uses the plain orientation angle, at least
    the optimiser's faded ``c_ori``, so ``after < no_motion`` is a real reduction."""
    after = optim.w_pos * summary["final_c_pos_m"] + optim.w_ori * np.radians(summary["final_c_ori_deg"])
    return float(after), float(summary["keypoint_cost_no_motion"])
