"""exo_planning.glove.GloveSchedule: glove commands held until their stamp, in stamp order."""

from exo_planning.glove import GloveSchedule


def test_commands_come_due_in_stamp_order_whatever_order_they_arrive_in():
    schedule = GloveSchedule()
    schedule.add(3_000, False)
    schedule.add(1_000, True)
    schedule.add(2_000, False)
    assert schedule.pop_due(999) == [] and len(schedule) == 3
    # At exactly its stamp a command is due (the first step at or after the stamp).
    assert schedule.pop_due(1_000) == [True]
    assert schedule.pop_due(5_000) == [False, False] and len(schedule) == 0


def test_equal_stamps_keep_the_order_they_were_added_in_and_clear_drops_all():
    schedule = GloveSchedule()
    schedule.add(10, True)
    schedule.add(10, False)
    assert schedule.pop_due(10) == [True, False]
    schedule.add(20, True)
    schedule.clear()
    assert schedule.pop_due(10**12) == []
