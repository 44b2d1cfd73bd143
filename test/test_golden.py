"""Defaults stay bit-identical: today's recordings equal the golden digests, message by message."""
import json

import pytest

from golden import GOLDEN_DIR, RUNS, compare, digest, simulate


@pytest.mark.parametrize('name', sorted(RUNS))
def test_recording_matches_golden_digest(name, tmp_path):
    path = tmp_path / f'{name}.mcap'
    simulate(name, path)
    expected = json.loads((GOLDEN_DIR / f'{name}.json').read_text())
    assert compare(expected, digest(path)) == []
