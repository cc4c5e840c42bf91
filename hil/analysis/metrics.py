"""Table 2 of the paper: maximum absolute errors for t >= 1 s, and the comparison with ours.

Pose errors come from the emulator's true pose against the desired workspace trajectory; leg
errors ``dq_i = q_i^d - q_i`` (5) from the true leg lengths; synchronization errors
``eps_i = c_i dq_i - c_{i+1} dq_{i+1}`` (9) with the controller's coupling coefficients.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

ROWS: tuple[str, ...] = (
    "X", "Y", "Z", "alpha", "beta", "gamma",
    "dq1", "dq2", "dq3", "dq4", "dq5", "dq6",
    "eps1", "eps2", "eps3", "eps4", "eps5", "eps6",
)  # fmt: skip
UNITS: dict[str, str] = {
    **{k: "m" for k in ("X", "Y", "Z")},
    **{k: "rad" for k in ("alpha", "beta", "gamma")},
    **{f"dq{i}": "m" for i in range(1, 7)},
    **{f"eps{i}": "" for i in range(1, 7)},
}

# Table 2 of Zhao, Li, Gao (maximum absolute errors, t >= 1 s), transcribed from the paper.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "fafs": dict(zip(ROWS, (
        0.0030, 0.0028, 0.0056, 0.0009, 0.0005, 0.0001,
        0.0043, 0.0048, 0.0053, 0.0049, 0.0059, 0.0061,
        0.0028, 0.0049, 0.0028, 0.0034, 0.0019, 0.0049,
    ), strict=True)),
    "as": dict(zip(ROWS, (
        0.0064, 0.0062, 0.0170, 0.0019, 0.0010, 0.0002,
        0.0115, 0.0121, 0.0133, 0.0124, 0.0152, 0.0156,
        0.0047, 0.0087, 0.0048, 0.0064, 0.0034, 0.0085,
    ), strict=True)),
    "pid": dict(zip(ROWS, (
        0.0074, 0.0076, 0.0095, 0.0014, 0.0014, 0.0001,
        0.0073, 0.0072, 0.0075, 0.0077, 0.0072, 0.0072,
        0.0069, 0.0099, 0.0054, 0.0118, 0.0049, 0.0139,
    ), strict=True)),
}  # fmt: skip


def table2(
    t_s: FloatArray,
    pose: FloatArray,
    pose_desired: FloatArray,
    q: FloatArray,
    q_desired: FloatArray,
    coupling: FloatArray,
    t_from_s: float = 1.0,
) -> dict[str, float]:
    """The 18 rows of Table 2 from time series (N,), (N, 6) each; max |.| for t >= t_from_s."""
    sel = t_s >= t_from_s - 1e-12
    if not np.any(sel):
        raise ValueError(f"no samples at t >= {t_from_s} s (run ends at {t_s[-1]:.3f} s)")
    e_pose = np.abs(pose_desired[sel] - pose[sel]).max(axis=0)
    dq = q_desired[sel] - q[sel]  # (5)
    c_dq = coupling[sel] * dq
    eps = c_dq - np.roll(c_dq, -1, axis=1)  # (9): eps_i = c_i dq_i - c_{i+1} dq_{i+1}
    values = np.concatenate([e_pose, np.abs(dq).max(axis=0), np.abs(eps).max(axis=0)])
    return {name: float(v) for name, v in zip(ROWS, values, strict=True)}


def comparison_markdown(
    results: Mapping[str, Mapping[str, float]], paper_keys: Mapping[str, str] | None = None
) -> str:
    """Paper's values and ours side by side, each of ours with its ratio to the paper's.

    ``paper_keys`` maps a column name to the paper's controller it is compared with (default:
    the same name; e.g. ``{"fafs@500Hz": "fafs"}``); a controller the paper does not have gets
    "-" for the paper's value and the ratio.
    """
    names = list(results)
    keys = {n: (paper_keys or {}).get(n, n) for n in names}
    head = "| error | " + " | ".join(f"paper {keys[n]} | ours {n} | ratio" for n in names) + " |"
    sep = "|---|" + "---|---|---|" * len(names)
    lines = [head, sep]
    for row in ROWS:
        cells = [f"{row} ({UNITS[row]})" if UNITS[row] else row]
        for n in names:
            ours = results[n][row]
            paper = PAPER_TABLE2.get(keys[n], {}).get(row)
            if paper is None:
                cells += ["-", _value(ours), "-"]
            else:
                ratio = ours / paper
                cells += [
                    f"{paper:.4f}",
                    _value(ours),
                    f"{ratio:.2f}" if ratio >= 0.1 else f"{ratio:.1g}",
                ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _value(x: float) -> str:
    """Four decimals as the paper prints; two significant digits below 1e-3 (not 0.0000)."""
    return f"{x:.4f}" if x >= 1e-3 or x == 0 else f"{x:.2g}"


def within_factor(
    ours: Mapping[str, float], paper: Mapping[str, float], factor: float
) -> list[str]:
    """Rows whose ratio ours/paper lies outside [1/factor, factor]."""
    return [r for r in ROWS if not (1 / factor <= ours[r] / paper[r] <= factor)]
