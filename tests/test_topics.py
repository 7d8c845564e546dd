"""Channel names live in one place (pipeline/topics.py): no other module of the pipeline or its stages
spells one out, so a renamed channel cannot leave a reader behind."""

from __future__ import annotations

import re
from pathlib import Path

from pipeline import topics

REPO = Path(__file__).resolve().parents[1]
NAMES = {v for k, v in vars(topics).items() if k.isupper() and isinstance(v, str)}


def test_every_channel_name_is_spelled_only_in_topics() -> None:
    assert len(NAMES) == 10
    names = "|".join(re.escape(n) for n in sorted(NAMES))
    literal = re.compile(r"""["'](""" + names + r""")["']""")
    found = []
    for path in sorted((REPO / "pipeline").rglob("*.py")) + sorted((REPO / "stages").rglob("*.py")):
        if path == REPO / "pipeline" / "topics.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if literal.search(line):
                found.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert found == []
