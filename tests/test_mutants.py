"""tools/mutants.py stays applicable: every curated mutation's snippet occurs exactly once in its
file (a refactor that moves the code makes it stale: repoint the entry), its replacement differs,
and the test files it names exist. Running the mutations is not part of the suite (about an hour)."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))
import mutants  # noqa: E402


def test_names_are_unique_and_there_are_at_least_thirty():
    names = [mu.name for mu in mutants.MUTATIONS]
    assert len(names) == len(set(names)) and len(names) >= 30


@pytest.mark.parametrize("mutation", mutants.MUTATIONS, ids=[mu.name for mu in mutants.MUTATIONS])
def test_mutation_applies_once_and_names_existing_tests(mutation):
    assert mutants.occurrences(mutation) == 1, f"stale: repoint {mutation.name} to where {mutation.path} moved"
    assert mutation.replacement != mutation.original
    assert mutation.tests and all((ROOT / t).is_file() for t in mutation.tests), mutation.tests
