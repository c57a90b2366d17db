"""The paper's published figures, for putting our results beside them.

Table 4 of Hu, He & Wei (2025), as docs/experiments.md quotes it: Experiment 1's
AMD and AVIR per guide path and formation size. These are reference values
for comparison only; nothing in the project is tuned to them.
"""

from __future__ import annotations

__all__ = ["TABLE4", "TABLE4_SIZES"]

TABLE4_SIZES = (10, 20, 30, 40, 50, 60, 70, 80, 90, 100)

_AMD = {
    "straight": (33.01, 20.86, 16.67, 14.18, 12.84, 11.74, 10.99, 10.11, 9.62, 9.22),
    "folded": (33.38, 21.01, 16.77, 14.40, 13.21, 12.04, 11.12, 10.36, 9.81, 9.36),
    "sine": (33.42, 23.51, 19.86, 16.70, 15.26, 14.40, 13.29, 12.48, 11.89, 11.18),
}
_AVIR = {
    "straight": (0.0875, 0.1214, 0.1376, 0.1493, 0.1570, 0.1626, 0.1674, 0.1709, 0.1753, 0.1799),
    "folded": (0.0891, 0.1234, 0.1384, 0.1510, 0.1600, 0.1675, 0.1736, 0.1792, 0.1824, 0.1870),
    "sine": (0.0786, 0.1113, 0.1285, 0.1402, 0.1487, 0.1549, 0.1616, 0.1675, 0.1725, 0.1758),
}

TABLE4: dict[str, dict[str, dict[int, float]]] = {
    path: {"AMD": dict(zip(TABLE4_SIZES, _AMD[path], strict=True)),
           "AVIR": dict(zip(TABLE4_SIZES, _AVIR[path], strict=True))}
    for path in _AMD
}
"""TABLE4[path]["AMD" | "AVIR"][N]; path is "straight" (0°), "folded" (60°) or "sine" (180°)."""
