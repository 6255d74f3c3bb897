"""core.sequence.SequenceGaps: the holes in a topic's publication sequence numbers.  No ROS."""
from nmr_formation.core.sequence import MAX_SWITCHES, SequenceGaps


def test_no_hole_no_count():
    g = SequenceGaps()
    assert [g.see(k) for k in range(1, 100)] == [0] * 99 and g.missed == 0


def test_a_hole_counts_its_size_and_the_first_number_counts_nothing():
    g = SequenceGaps()
    assert g.see(500) == 0                       # a writer that published before the reader came
    assert g.see(501) == 0 and g.see(510) == 8 and g.see(511) == 0 and g.see(600) == 88
    assert g.missed == 96


def test_a_new_writer_goes_on_from_its_numbers():
    g = SequenceGaps()
    for k in (1, 2, 5):
        g.see(k)
    assert g.see(1) == 0 and g.see(3) == 1 and g.missed == 3 and g.active   # respawned publisher


def test_interleaved_writers_stop_the_count():
    g = SequenceGaps()
    seqs = [1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 9]
    out = [g.see(k) for k in seqs]
    assert not g.active and g.switches == MAX_SWITCHES + 1
    assert out[-1] == 0 and g.missed == 0


def test_no_numbers_no_count():
    g = SequenceGaps()
    assert [g.see(None), g.see(0), g.see(None)] == [0, 0, 0] and g.missed == 0 and g.active


def test_stop_undoes_the_last_gap():
    g = SequenceGaps()
    g.see(1), g.see(5)
    gap = g.see(40)
    g.stop(undo=gap)
    assert g.missed == 3 and not g.active and g.see(100) == 0
