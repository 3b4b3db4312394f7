"""Vehicle ids for people: compact lists, and many vehicles' answers grouped by what they said.

Twenty vehicles refusing for one reason is one line, not twenty: the runner's progress lines,
the event log, ``swarmgcs status`` and the TUI all print ids this way.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

__all__ = ["compact_ids", "group_by_text", "grouped_lines"]


def compact_ids(ids: Iterable[int], limit: int = 6) -> str:
    """``[1, 2, 3, 7, 9, 10]`` -> ``"1-3, 7, 9-10"``; long lists are cut (``"... (40)"``)."""
    s = sorted(set(int(i) for i in ids))
    runs: list[str] = []
    i = 0
    while i < len(s):
        j = i
        while j + 1 < len(s) and s[j + 1] == s[j] + 1:
            j += 1
        runs.append(str(s[i]) if i == j else f"{s[i]}-{s[j]}")
        i = j + 1
    if len(runs) > limit:
        return ", ".join(runs[:limit]) + f", ... ({len(s)})"
    return ", ".join(runs)


def group_by_text(texts: Mapping[int, str]) -> list[tuple[str, list[int]]]:
    """{vehicle id: text} -> [(text, sorted ids)], the most common text first."""
    groups: dict[str, list[int]] = {}
    for sysid, text in texts.items():
        groups.setdefault(str(text), []).append(int(sysid))
    return sorted(((t, sorted(ids)) for t, ids in groups.items()), key=lambda g: -len(g[1]))


def grouped_lines(texts: Mapping[int, str], limit: int = 12) -> str:
    """{vehicle id: text} -> ``"vehicles 1-8: Arm: GCS failsafe on; vehicle 9: ..."``."""
    parts = []
    for text, ids in group_by_text(texts):
        noun = "vehicle" if len(ids) == 1 else "vehicles"
        parts.append(f"{noun} {compact_ids(ids, limit)}: {text}")
    return "; ".join(parts)
