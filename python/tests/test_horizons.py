"""`python -m dtpipe_sim.horizons` on small reports written here."""

import json

import pytest

from dtpipe_sim.horizons import compare


def report(path, horizon, episodes):
    """A complete single-target report holding `episodes` as (success, steps) pairs."""
    path.write_text(
        json.dumps(
            {
                "complete": True,
                "horizon": horizon,
                "results": [
                    {
                        "episodes": [
                            {"episode": i, "seed": 100 + i, "success": s, "steps": n}
                            for i, (s, n) in enumerate(episodes)
                        ]
                    }
                ],
            }
        )
    )
    return path


def test_counts_timeouts_that_a_longer_horizon_turns_into_successes(tmp_path):
    short = report(
        tmp_path / "a.json", 200, [(True, 120), (True, 190), (False, 200), (False, 200), (False, 200)]
    )
    long = report(
        tmp_path / "b.json", 400, [(True, 120), (True, 190), (True, 250), (True, 390), (False, 400)]
    )
    assert compare(short, long) == [
        "horizon 200: 2/5 succeed",
        "horizon 400: 4/5 succeed",
        "episode by episode up to step 200: the same",
        "of the 3 that fail at 200: 1 by step 300, 2 by step 400",
        "of the 2 successes at 200: 1 after step 150, 1 after step 180",
    ]


def test_names_episodes_that_differ_within_the_short_horizon(tmp_path):
    short = report(tmp_path / "a.json", 200, [(True, 120), (False, 200)])
    long = report(tmp_path / "b.json", 400, [(True, 121), (True, 150)])
    differ = compare(short, long)[2]
    assert differ == "episode by episode up to step 200: 2 differ (episodes [0, 1])"


def test_refuses_reports_in_the_wrong_order(tmp_path):
    short = report(tmp_path / "a.json", 200, [(True, 120)])
    long = report(tmp_path / "b.json", 400, [(True, 120)])
    with pytest.raises(SystemExit, match="is not shorter"):
        compare(long, short)
