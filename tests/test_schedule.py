import numpy as np
import pytest

from mdd.errors import ScheduleError
from mdd.schedule import Schedule


def test_paper_kitchen_schedule():
    s = Schedule.parse("4x10,6x21")
    assert s.horizon == 32
    assert s.span == 166
    assert s.jumps[:10] == (4,) * 10 and s.jumps[10:] == (6,) * 21
    assert str(s) == "4x10,6x21"
    assert s.first_jump == 4
    assert not s.is_uniform


def test_dv_schedule_and_uniform_constructor():
    s = Schedule.parse("15x31")
    assert s == Schedule.uniform(15, 32)
    assert s.horizon == 32 and s.span == 465 and s.is_uniform
    np.testing.assert_array_equal(s.offsets, np.arange(32) * 15)


def test_explicit_list_offsets_and_compact_string():
    s = Schedule.parse("4,4,6")
    assert s.jumps == (4, 4, 6)
    np.testing.assert_array_equal(s.offsets, [0, 4, 8, 14])
    assert str(s) == "4x2,6"
    assert Schedule.parse(str(s)) == s
    assert Schedule.parse([4, 4, 6]) == s
    assert repr(s) == "Schedule('4x2,6', H=4, span=14)"


def test_string_form_is_stable_across_spellings():
    assert str(Schedule.parse(" 4 x 2 , 4,6x1 ")) == "4x3,6"
    assert hash(Schedule.parse("2,2")) == hash(Schedule.parse("2x2"))


@pytest.mark.parametrize("spec, words", [
    ("", "empty"),
    ("   ", "empty"),
    ("0x5", "below 1"),
    ("4,-1", "not 'K' or 'KxN'"),
    ("4.5x3", "not 'K' or 'KxN'"),
    ("fourx3", "not 'K' or 'KxN'"),
    ("4x0", "repeats a jump 0 times"),
    ("4,,4", "not 'K' or 'KxN'"),
])
def test_invalid_specs_name_the_problem(spec, words):
    with pytest.raises(ScheduleError, match=words):
        Schedule.parse(spec)


def test_non_integer_jumps_rejected():
    with pytest.raises(ScheduleError, match="not an integer"):
        Schedule((4, 2.5))
    with pytest.raises(ScheduleError, match="empty"):
        Schedule(())


def test_validate_against_task_limits():
    s = Schedule.parse("4x10,6x21")
    assert s.validate(horizon=32, max_span=280) is s
    with pytest.raises(ScheduleError, match="horizon is 40"):
        s.validate(horizon=40)
    with pytest.raises(ScheduleError, match="spans 166 steps, longer than the task's limit of 100"):
        s.validate(max_span=100)
