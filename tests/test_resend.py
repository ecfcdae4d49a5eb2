"""ResendBook on its own: ranges merge, fall due, are asked for, then lost or forgotten."""

from __future__ import annotations

from triscan.fusion.resend import MissingSeqs, ResendBook, SeqTracker


def _missing(trackers: dict[str, SeqTracker]) -> MissingSeqs:
    def missing(robot: str, boot: int, first: int, last: int) -> list[int]:
        t = trackers.get(robot)
        return t.missing(boot, first, last) if t is not None else []
    return missing


def test_overlapping_and_touching_ranges_merge_per_robot_and_boot() -> None:
    book = ResendBook(resend_after_s=1.0, attempts=2)
    book.add("a", 1, 0, 9, now=0.0)
    book.add("a", 1, 10, 19, now=0.5)  # touches: one range 0..19, as old as its oldest part
    book.add("a", 2, 5, 6, now=0.0)  # another boot
    book.add("b", 1, 0, 3, now=0.0)  # another robot
    assert len(book) == 3
    seen = SeqTracker()
    for s in (0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18):
        seen.seen(1, s)
    out = book.due(1.0, _missing({"a": seen}))
    assert out.requests == [("a", 1, [3, 19]), ("a", 2, [5, 6])] and out.missed == 4 and out.lost == 0
    assert len(book) == 2  # b is unknown: nothing to ask it for, forgotten


def test_asked_at_most_attempts_times_then_lost() -> None:
    book = ResendBook(resend_after_s=1.0, attempts=2)
    book.add("a", 1, 0, 2, now=0.0)
    missing = _missing({"a": SeqTracker()})
    assert book.due(0.9, missing).requests == []  # not due yet
    assert [book.due(t, missing).requests for t in (1.0, 1.5, 2.0)] == [[("a", 1, [0, 1, 2])], [],
                                                                          [("a", 1, [0, 1, 2])]]
    last = book.due(3.0, missing)
    assert last.requests == [] and last.lost == 3 and last.missed == 0 and len(book) == 0


def test_a_range_that_grows_is_asked_about_again_before_it_is_lost() -> None:
    # a jump made one Profile's range, asked for until its attempts ran out; then the sweep's
    # SweepDone names the whole sweep: its other Profiles are asked about before any is lost
    book = ResendBook(resend_after_s=1.0, attempts=2)
    book.add("a", 1, 23, 23, now=0.0)
    missing = _missing({"a": SeqTracker()})
    assert [book.due(t, missing).requests for t in (1.0, 2.0)] == [[("a", 1, [23])], [("a", 1, [23])]]
    book.add("a", 1, 0, 60, now=2.5)
    out = book.due(3.0, missing)
    assert out.lost == 0 and out.requests == [("a", 1, list(range(61)))]
    book.add("a", 1, 10, 20, now=3.5)  # inside what is being asked already: no new attempts
    assert book.due(4.0, missing).requests == [("a", 1, list(range(61)))]
    assert book.due(5.0, missing).lost == 61


def test_the_book_keeps_at_most_max_checks_ranges() -> None:
    book = ResendBook(resend_after_s=1.0, attempts=1, max_checks=3)
    for k in range(5):
        book.add("a", 1, 10 * k, 10 * k + 1, now=0.0)
    assert len(book) == 3
    assert [r[2] for r in book.due(1.0, _missing({"a": SeqTracker()})).requests] == [[20, 21], [30, 31], [40, 41]]
