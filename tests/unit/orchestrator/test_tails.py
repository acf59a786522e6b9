import numpy as np

from services.orchestrator.tails import Tails


def test_the_tail_is_what_the_robot_did_not_execute_of_the_chunk_right_before():
    t = Tails(max_sessions=2)
    chunk = np.arange(8 * 2, dtype=np.float32).reshape(8, 2)
    t.put("a", 3, chunk, 6)
    np.testing.assert_array_equal(t.get("a", 4), chunk[6:])
    assert t.get("a", 5) is None and t.get("a", 3) is None and t.get("b", 4) is None
    t.put("a", 4, chunk, 8)  # executed whole: nothing left to be coherent with
    assert t.get("a", 5) is None
    t.put("b", 0, chunk, 4)
    t.put("c", 0, chunk, 4)  # over max_sessions: the least recently stepped ("a") goes
    assert t.get("a", 5) is None and t.get("b", 1) is not None
    t.drop("b")
    assert t.get("b", 1) is None
