import optuna
import pytest

from mdd.errors import ConfigError
from mdd.schedule import Schedule
from mdd.sweep.space import ConstraintViolation, SearchSpace, load_space, segment_lengths, space_for


def write(tmp_path, text):
    path = tmp_path / "space.yaml"
    path.write_text(text)
    return path


def test_repository_spaces_load():
    space = space_for("maze2d")
    assert space.domain == "maze2d" and space.horizon == 32
    assert space.min_segments == 1 and space.max_segments == 3


@pytest.mark.parametrize("weights, total, expected", [
    ([1.0], 31, [31]),
    ([10 / 31, 21 / 31], 31, [10, 21]),
    ([0.05, 1.0], 31, [1, 30]),
    ([0.01, 0.01, 1.0], 31, [1, 1, 29]),
    ([1, 1, 1], 31, [11, 10, 10]),
    ([0.05, 0.05, 0.05], 3, [1, 1, 1]),
])
def test_segment_lengths_sum_to_the_jump_count(weights, total, expected):
    lengths = segment_lengths(weights, total)
    assert lengths == expected and sum(lengths) == total and min(lengths) >= 1


@pytest.mark.parametrize("schedule", ["15x31", "4x10,6x21", "2x5,30x20,9x6"])
def test_enqueued_reference_parameters_replay_the_schedule(schedule):
    space = SearchSpace(domain="x", horizon=32, max_segments=3, jump_low=1, jump_high=30)
    params = space.params_for(schedule)
    trial = optuna.trial.FixedTrial(params)
    assert space.sample(trial) == Schedule.parse(schedule)


def test_sampled_schedules_have_the_horizon_and_respect_bounds():
    space = SearchSpace(domain="x", horizon=32, min_segments=1, max_segments=3, jump_low=2, jump_high=9)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(30):
        s = space.sample(study.ask())
        assert s.horizon == 32 and all(2 <= k <= 9 for k in s.jumps)
        assert space.in_bounds(s)


def test_span_constraints_raise_violations():
    space = SearchSpace(domain="x", horizon=4, span_min=10, span_max=20)
    with pytest.raises(ConstraintViolation, match="span 3 < span.min 10"):
        space.check(Schedule.parse("1x3"))
    with pytest.raises(ConstraintViolation, match="span 30 > span.max 20"):
        space.check(Schedule.parse("10x3"))
    space.check(Schedule.parse("5x3"))


@pytest.mark.parametrize("text, words", [
    ("horizon: 32", "missing key domain"),
    ("domain: maze2d", "missing key horizon"),
    ("domain: maze2d\nhorizon: 32\njumps: {low: 1}", "unknown key jumps"),
    ("domain: maze2d\nhorizon: 32\njump: {lo: 1}", "unknown key jump.lo"),
    ("domain: maze2d\nhorizon: 32\njump: {low: 9, high: 3}", "jump range [9, 3] is empty"),
    ("domain: maze2d\nhorizon: 32\nsegments: {min: 3, max: 2}", "segments range [3, 2] is empty"),
    ("domain: maze2d\nhorizon: 32\njump: {low: 1, high: 2}\nspan: {min: 100}", "span.min 100 is impossible"),
    ("domain: maze2d\nhorizon: 32\nspan: {min: 300, max: 200}", "span range [300, 200] is empty"),
    ("domain: maze2d\nhorizon: thirty", "key horizon must be a int"),
    ("domain: maze2d\nhorizon: 32\njump: {low: 1.5}", "jump.low must be an integer"),
    ("domain: maze2d\nhorizon: 32\nsampler: grid", "sampler 'grid'"),
    ("[1, 2]", "expected a mapping"),
    ("domain: [unclosed", "not valid YAML"),
])
def test_bad_space_files_name_the_key(tmp_path, text, words):
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
        load_space(write(tmp_path, text))


def test_cli_overrides_are_validated():
    space = space_for("maze2d")
    assert space.with_overrides(jump_high=12, jump_low=None).jump_high == 12
    with pytest.raises(ConfigError, match="jump range"):
        space.with_overrides(jump_low=20, jump_high=10)
