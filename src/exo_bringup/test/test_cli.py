"""Tests of the `exo` command's checks that run before any process starts."""

import pytest

from exo_bringup import cli


@pytest.mark.parametrize(
    "value, ok", [("", True), ("0", True), ("232", True), ("233", False), ("x1", False), ("-1", False)]
)
def test_ros_domain_id_is_checked(value, ok):
    problem = cli.check_ros_domain_id({"ROS_DOMAIN_ID": value} if value else {})
    assert (problem == "") is ok
    if not ok:
        assert f"ROS_DOMAIN_ID={value!r}" in problem and "0..232" in problem


def test_exo_run_refuses_a_bad_domain_before_starting_anything(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("ROS_DOMAIN_ID", "250")
    assert cli.main(["run", "drinking", "--out", str(tmp_path / "run")]) == 2
    assert "ROS_DOMAIN_ID='250' is not a domain id" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # nothing was started or written
