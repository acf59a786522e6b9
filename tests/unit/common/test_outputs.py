from services.common.outputs import output_folder


def test_an_output_folder_is_made_with_its_parents(tmp_path):
    assert output_folder(tmp_path / "a" / "b", "--out") is None and (tmp_path / "a" / "b").is_dir()
    assert output_folder(tmp_path / "a" / "b", "--out") is None  # already there


def test_a_folder_that_cannot_be_made_is_one_line_naming_the_flag(tmp_path):
    (tmp_path / "file").write_text("x")
    said = output_folder(tmp_path / "file" / "sub", "--out")
    assert said is not None and said.startswith("--out: cannot make") and "\n" not in said
