import numpy as np
import pytest

from p3bench.data.names import ALL_NAMES, parse_dataset_name
from p3bench.errors import P3BenchError
from p3bench.tasks import TASKS, get_task, normalized_score


def test_normalized_score_endpoints_and_arrays():
    for task in TASKS.values():
        assert normalized_score(task, task.ref_min_score) == pytest.approx(0.0)
        assert normalized_score(task.name, task.ref_max_score) == pytest.approx(100.0)
    hopper = get_task("hopper")
    midpoint = (hopper.ref_min_score + hopper.ref_max_score) / 2
    scores = normalized_score(hopper, np.array([hopper.ref_min_score, midpoint]))
    np.testing.assert_allclose(scores, [0.0, 50.0])
    # D4RL's hopper REF_MAX: a return of 3234.3 is 100, 1000 is about 31.35
    assert normalized_score("hopper", 1000.0) == pytest.approx(
        100 * (1000 + 20.272305) / (3234.3 + 20.272305)
    )


def test_fifteen_names_parse():
    assert len(ALL_NAMES) == 15
    name = parse_dataset_name("walker2d-medium-replay")
    assert (name.env, name.dataset_type, name.source) == ("walker2d", "medium-replay", None)
    imported = parse_dataset_name("hopper-medium@d4rl")
    assert (
        imported.source == "d4rl"
        and str(imported) == "hopper-medium@d4rl"
        and imported.base == "hopper-medium"
    )
    assert name.task.gym_id == "Walker2d-v5"


@pytest.mark.parametrize(
    ("reference", "closest"),
    [
        ("hoper-medium", "hopper-medium"),
        ("walker-expert", "walker2d-expert"),
        ("hopper-mediumreplay", "hopper-medium-replay"),
    ],
)
def test_unknown_dataset_name_suggests_closest_and_lists_valid(reference, closest):
    with pytest.raises(P3BenchError) as raised:
        parse_dataset_name(reference)
    message = str(raised.value)
    assert f"'{reference}'" in message and f"Did you mean '{closest}'" in message
    assert all(valid in message for valid in ALL_NAMES)


def test_unknown_env_and_source():
    with pytest.raises(P3BenchError, match="Did you mean 'halfcheetah'"):
        get_task("half_cheetah")
    with pytest.raises(P3BenchError, match="import source 'd4lr'"):
        parse_dataset_name("hopper-medium@d4lr")
