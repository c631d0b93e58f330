"""The README stays a user's page: short, no commit hashes, its results brief, its links alive."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HASH = re.compile(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b")


def _section(text: str, title: str) -> list[str]:
    lines = text.splitlines()
    start = lines.index(f"## {title}")
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
    return lines[start:end]


def test_the_readme_is_short_and_cites_no_commit():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250, "README.md is past 250 lines: move detail to reports/ or benchmarks/"
    assert not HASH.findall(text), f"README.md cites commit hashes {HASH.findall(text)}: history is git's"
    assert len(_section(text, "Results in brief")) <= 25


def test_results_logs_stay_short():
    assert len((ROOT / "benchmarks" / "RESULTS.md").read_text().splitlines()) <= 200


def test_the_readmes_links_resolve():
    text = (ROOT / "README.md").read_text()
    targets = [t for t in re.findall(r"\]\(([^)#]+)\)", text) if "://" not in t]
    missing = [t for t in targets if not (ROOT / t).exists()]
    assert targets and not missing, missing


def test_the_hash_pattern_finds_hashes_and_not_numbers():
    assert HASH.findall("at 21d7b7e and 3df12d3") == ["21d7b7e", "3df12d3"]
    assert HASH.findall("--steps 1000000, a decade, facade") == []
