from services.experiments.records import steering_record


def test_a_record_counts_the_candidates_the_world_model_was_asked_for():
    full = steering_record("", 3.0, 0.1, False, 5, 0)
    assert int(full["predicted"]) == 5 and not full["skipped"] and not full["reduced"]
    partial = steering_record("partial", 3.0, 0.1, False, 5, 3)  # asked for all 5, 3 arrived in time
    assert int(partial["predicted"]) == 5 and partial["partial"]
    reduced = steering_record("reduced", 1.0, 0.0, False, 5, 2)
    assert int(reduced["predicted"]) == 2 and reduced["reduced"] and not reduced["partial"]
    skipped = steering_record("skipped", 0.5, 0.0, False, 5, 0)
    assert int(skipped["predicted"]) == 0 and skipped["skipped"]
