"""The vehicle-text de-duplication (offboard.flight.core.texts): a text repeated within TEXT_REPEAT_S is not shown again."""
from __future__ import annotations

from offboard.flight.core.texts import TEXT_REPEAT_S, TEXTS_TRACKED, TextFilter


def test_a_text_is_shown_again_only_after_the_repeat_period():
    texts = TextFilter()
    assert texts.show("Armed", 10.0)
    assert not texts.show("Armed", 10.0 + TEXT_REPEAT_S / 2)
    assert texts.show("Disarmed", 10.5)                  # another text is not held back
    assert texts.show("Armed", 10.0 + TEXT_REPEAT_S)


def test_the_memory_is_bounded_and_forgets_all_at_once():
    texts = TextFilter()
    for k in range(TEXTS_TRACKED):
        assert texts.show(f"text {k}", 0.0)
    assert not texts.show("text 0", 0.1)
    assert texts.show("one more", 0.1)                   # the table was full: forgotten, then this one kept
    assert texts.show("text 0", 0.2)
