"""The fifth hostile pass (issue 14) on the command line, the readers and the outputs (h6io): each class's
members listed, each through the guard of its class."""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import pytest

from evland3d.cli import main
from evland3d.cli_parser import build_parser

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_clouds" / "floor_boxes_tum"
BIG = "1" + "0" * 30  # 10^30: was accepted by --max-frames
TOP = 2**31 - 1


def _one_error_line(capsys, option: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"evland3d: error: argument {option}:"), err
    return err[0]


# every whole-number option: (the command line before it, the option, its lowest and highest value)
WHOLE_NUMBER_OPTIONS = [
    (["process", "REC"], "--max-frames", 1, TOP),
    (["onboard", "--source", "REC", "--dry-run"], "--max-frames", 1, TOP),
    (["ros2", "--dry-run"], "--max-frames", 1, TOP),
    (["inspect", "REC"], "--frame", 0, TOP),
    (["simulate"], "--seed", 0, TOP),
    (["sitl"], "--seed", 0, TOP),
    (["sitl"], "--companion-port", 0, 65535),
    (["sitl"], "--gcs-port", 0, 65535),
    (["sitl"], "--camera-port", 0, 65535),
    (["evaluate"], "--seeds", 1, 10_000),
    (["evaluate"], "--frames", 1, 1_000_000),
    (["evaluate"], "--jobs", 1, 256),
    (["evaluate"], "--sensitivity-seeds", 0, 10_000),
    (["evaluate"], "--land-seeds", 0, 10_000),
]


@pytest.mark.parametrize("before, option, low, high", WHOLE_NUMBER_OPTIONS, ids=lambda v: str(v))
@pytest.mark.parametrize("given", ["low-1", "high+1", BIG, "9" * 5000, "1e3", "", "five"])
def test_every_whole_number_option_out_of_its_range_is_one_line_exit_2(before, option, low, high, given, capsys):
    """``--max-frames 10^30`` (and ``--frame``, ``--companion-port`` ... as ``type=int``) was accepted:
    every whole-number option now has a range, at most the config's 2^31 - 1, said with the value (cut)."""
    text = {"low-1": str(low - 1), "high+1": str(high + 1)}.get(given, given)
    assert main([*before, f"{option}={text}"]) == 2
    line = _one_error_line(capsys, option)
    assert f"expected a whole number in [{low}, {high}]" in line
    assert len(line) < 200


@pytest.mark.parametrize("before, option, low, high", WHOLE_NUMBER_OPTIONS, ids=lambda v: str(v))
def test_every_whole_number_option_takes_the_ends_of_its_range(before, option, low, high):
    parser = build_parser()
    for value in (low, high):
        args = parser.parse_args([*before, f"{option}={value}"])
        assert getattr(args, option.lstrip("-").replace("-", "_")) == value


def _actions(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _actions(sub)
        else:
            yield action


def test_no_option_is_parsed_by_bare_int_and_the_list_above_is_every_whole_number_option():
    """The class's guard is ``cli_parser._whole_number``: no option reads ``type=int`` (unbounded), and the
    table above names each option that takes a whole number."""
    bare = [a.option_strings for a in _actions(build_parser()) if a.type is int]
    assert bare == []
    whole = {
        opt
        for a in _actions(build_parser())
        if getattr(a.type, "__qualname__", "").startswith("_whole_number")
        for opt in a.option_strings
        if opt.startswith("--")
    }
    assert whole == {option for _, option, _, _ in WHOLE_NUMBER_OPTIONS}


def test_a_whole_number_takes_the_plain_forms_int_takes():
    from evland3d.cli_parser import _whole_number

    parse = _whole_number(1, 100)
    assert [parse(t) for t in ("7", " 7", "+7", "07", "1_0")] == [7, 7, 7, 7, 10]


# ---- an option given twice (h7 13: argparse kept the last without a word) ----

#: the actions meant to be given more than once, or that mean the same given twice (a flag)
_REPEATABLE = (
    argparse._AppendAction,
    argparse._CountAction,
    argparse._StoreConstAction,  # store_true / store_false: a flag twice is the flag
    argparse._HelpAction,
)


def _single_valued_options():
    """(command, option, a value it takes) for every option of every subcommand that takes one value."""
    top = build_parser()
    sub = next(a for a in top._actions if isinstance(a, argparse._SubParsersAction))
    for command, parser in sub.choices.items():
        for action in parser._actions:
            if not action.option_strings or isinstance(action, _REPEATABLE):
                continue
            if action.nargs == argparse.REMAINDER:  # ros2 --ros-args: the rest of the line, given once by its nature
                continue
            value = str(action.choices[0]) if action.choices else "1"
            yield command, max(action.option_strings, key=len), value


SINGLE_VALUED = list(_single_valued_options())


def test_the_walk_finds_the_options_of_the_finding():
    found = {(c, o) for c, o, _ in SINGLE_VALUED}
    for pair in [("process", "--config"), ("process", "--out"), ("process", "--max-frames"), ("onboard", "--source")]:
        assert pair in found
    assert ("inspect", "--frame") in found and ("sitl", "--speedup") in found  # a mutually exclusive group's too
    assert not any(o in ("--set", "--verbose", "--dry-run") for _, o, _ in SINGLE_VALUED)


@pytest.mark.parametrize("command, option, value", SINGLE_VALUED, ids=lambda v: str(v))
def test_every_single_valued_option_given_twice_is_one_line_exit_2(command, option, value, capsys):
    """``--config A --config B`` ran with B alone, ``onboard --source A --source B`` flew B: every option
    that takes one value is ``cli_parser._Once``, and a second one is refused before anything runs."""
    assert main([command, option, value, f"{option}={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"evland3d: error: {option} given twice; give it once"), err


def test_config_given_twice_says_how_to_layer_and_an_abbreviation_is_named_in_full(capsys):
    assert main(["process", "REC", "--conf", "a.yaml", "--config", "b.yaml"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "evland3d: error: --config given twice; give it once (use --set to override single keys)"


def test_repeatable_options_stay_repeatable_and_leave_nothing_in_the_namespace():
    args = build_parser().parse_args(
        ["process", "REC", "--set", "belief.tau=0.8", "--set", "belief.alpha=0.2", "-v", "-v", "--report", "--report"]
    )
    assert args.overrides == ["belief.tau=0.8", "belief.alpha=0.2"] and args.verbose == 2 and args.report
    assert not any(name.startswith("_") for name in vars(args))


# ---- counts said with their noun ("onboard: 1 frames") ----


def _recording(tmp_path: Path, frames: int, unusable: int = 0) -> Path:
    rec = tmp_path / "rec"
    shutil.copytree(SAMPLE, rec)
    lines = (rec / "depth.txt").read_text().splitlines()
    head = [x for x in lines if x.startswith("#")]
    body = [x for x in lines if not x.startswith("#")][:frames]
    (rec / "depth.txt").write_text("\n".join(head + body) + "\n")
    for line in body[:unusable]:  # an 8-bit PNG of the camera's size: that frame's FrameError
        import numpy as np
        from PIL import Image

        target = rec / line.split()[1]
        w, h = Image.open(target).size
        Image.fromarray(np.full((h, w), 7, np.uint8)).save(target)
    return rec


def test_onboard_says_1_frame_and_1_setpoint(tmp_path, capsys):
    rec = _recording(tmp_path, 3)
    assert (
        main(["onboard", "--source", str(rec), "--dry-run", "--log", str(tmp_path / "l.jsonl"), "--max-frames", "1"])
        == 0
    )
    out = capsys.readouterr().out
    assert "onboard: 1 frame, final state" in out and ", 1 setpoint sent," in out, out


def test_inspect_of_a_one_frame_recording_says_1_frame(tmp_path, capsys):
    rec = _recording(tmp_path, 1)
    assert main(["inspect", str(rec), "--frame", "4", "--out", str(tmp_path / "i")]) == 2
    err = capsys.readouterr().err
    assert "has 1 frame (0..0)" in err, err


@pytest.mark.parametrize("command", ["process", "onboard"])
def test_two_unusable_frames_say_1_more_unusable_frame(command, tmp_path, capsys):
    rec = _recording(tmp_path, 2, unusable=2)
    argv = (
        ["process", str(rec), "--out", str(tmp_path / "o"), "--no-progress"]
        if command == "process"
        else ["onboard", "--source", str(rec), "--dry-run", "--log", str(tmp_path / "l.jsonl")]
    )
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.rstrip().endswith("(and 1 more unusable frame)"), err


def test_every_count_a_user_reads_goes_through_counted():
    """The class's members in the source: an f-string that puts a number before a plural noun of a count
    (frames, setpoints, jobs, cases, seeds, runs; poses, files, vertices, points, lines, messages: "10 poses for
    1 cloud files", hostile pass h7 17) is a message that says "1 frames"; they use
    ``inputs.counted``, the one definition."""
    nouns = r"(frames|setpoints|jobs|cases|seeds|runs(?! past)|poses|files|vertices|points|lines|messages)"
    found = []
    for path in sorted((ROOT / "evland3d").rglob("*.py")):
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"\{[^{}]*\} " + nouns + r"\b", line):
                found.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()}")
    assert found == []


def test_counted():
    from evland3d.inputs import counted

    assert [counted(n, "frame") for n in (0, 1, 2)] == ["0 frames", "1 frame", "2 frames"]
    assert [counted(n, "vertex", "vertices") for n in (1, 3)] == ["1 vertex", "3 vertices"]


def test_onboard_announces_its_skipped_frames_as_process_does(tmp_path, capsys, caplog):
    """`onboard` skipped bad frames without a word (stderr empty, "onboard: 9 frames, ..."; hostile pass h7
    16) while `process` announced them: the companion step announces them with the same SkipWarnings
    (held until a frame is used, at most MAX_SKIP_WARNINGS), and the summary line counts them."""
    import logging

    rec = _recording(tmp_path, 4, unusable=1)
    caplog.set_level(logging.WARNING)
    argv = ["onboard", "--source", str(rec), "--dry-run", "--log", str(tmp_path / "l.jsonl")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "onboard: 3 frames, 1 bad frame skipped, final state" in out, out
    said = [r.getMessage() for r in caplog.records if r.getMessage().startswith("skipping")]
    assert len(said) == 1 and said[0].startswith("skipping a frame: ") and "1000.000000.png" in said[0], said
