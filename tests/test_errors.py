from any2policy.common.errors import DataError, format_time_ns


def test_data_error_names_file_topic_and_exact_time():
    e = DataError("image size changed", file="a.mcap", topic="/cam", t_ns=1_700_000_000_000_000_005)
    assert str(e) == "a.mcap: /cam @ 1700000000.000000005 s: image size changed"


def test_at_fills_only_unknown_fields():
    e = DataError("bad", topic="/x").at(file="f.bag", topic="/ignored", t_ns=2_000_000_001)
    assert str(e) == "f.bag: /x @ 2.000000001 s: bad"


def test_negative_times_keep_their_sign():
    assert format_time_ns(-1_500_000_000) == "-1.500000000 s"
