"""Tests of the S-CoT text contract in `dualpath_rewards`: prompts render to the texts
the Rust runtime renders (the tokenizer fixture the Rust tests check), outputs parse as
`dualpath validate` reads them, the action line round-trips, the vocabularies are the
runtime's, and bad input raises an exception naming what is wrong.

The `dualpath` binary is DUALPATH_BIN (scripts/test_python.sh sets it), else
target/debug/dualpath; it must exist: these tests never skip.
"""

import json
import os
import subprocess
from pathlib import Path

import pytest

import dualpath_rewards as dr

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("DUALPATH_BIN", ROOT / "target" / "debug" / "dualpath"))
PREDICTIONS = ROOT / "examples" / "predictions.jsonl"
LABELS = ROOT / "examples" / "labels.jsonl"
# Written from the Rust renderer (shared/qwen3vl/tests/tokenizer_parity.rs checks it).
TOKENIZER_FIXTURE = ROOT / "shared" / "qwen3vl" / "tests" / "fixtures" / "tokenizer" / "qwen3.json"
# The frames of that fixture, as tokenizer_parity.rs `cases()` lists them: ego, command, tokens.
FIXTURE_FRAMES = [
    ((9.560439293403503, -0.5745616527902194, 0.0), "unknown", 55),
    ((0.0, 0.0, -0.0312), "left", 16),
    ((31.25, 1.8, 0.25), "right", 256),
]
EGO = (8.2, -0.3, 0.01)


def test_prompts_equal_the_rust_renderers_texts():
    prompts = {p["name"]: p["text"] for p in json.loads(TOKENIZER_FIXTURE.read_text())["prompts"]}
    assert len(prompts) == 2 * len(FIXTURE_FRAMES)
    for i, (ego, command, tokens) in enumerate(FIXTURE_FRAMES):
        for kind in ("fast", "slow"):
            assert dr.render_prompt(kind, *ego, command, tokens) == prompts[f"{kind}-{i}"], f"{kind}-{i}"


def test_a_template_file_renders_as_the_builtin_and_the_files_are_the_builtins():
    for kind in ("fast", "slow"):
        path = ROOT / "configs" / "prompts" / f"{kind}.txt"
        builtin = dr.render_prompt(kind, *EGO, "left", 3)
        assert dr.render_prompt(kind, *EGO, "left", 3, template_path=path) == builtin
        assert dr.render_prompt(kind, *EGO, "left", 3, template_path=str(path)) == builtin
        image = "<|vision_start|>" + "<|image_pad|>" * 3 + "<|vision_end|>"
        want = (
            path.read_text()
            .replace("{speed_mps}", "8.200")
            .replace("{accel_mps2}", "-0.300")
            .replace("{yaw_rate_rps}", "0.010")
            .replace("{command}", "left")
            .replace("{image}", image)
        )
        assert builtin == want


def test_chat_messages_lay_out_to_the_prompt_with_one_image_token():
    for kind in ("fast", "slow"):
        messages = dr.chat_messages(kind, *EGO, "straight", image="frame.png")
        assert [m["role"] for m in messages] == ["system", "user"]
        assert {"type": "image", "image": "frame.png"} in messages[1]["content"]
        # The Qwen chat layout (configs' CHAT_TEMPLATE) with the generation prompt.
        text = ""
        for m in messages:
            body = "".join(
                p["text"] if p["type"] == "text" else "<|vision_start|><|image_pad|><|vision_end|>"
                for p in m["content"]
            )
            text += f"<|im_start|>{m['role']}\n{body}<|im_end|>\n"
        assert text + "<|im_start|>assistant\n" == dr.render_prompt(kind, *EGO, "straight", 1)


def test_outputs_parse_as_dualpath_validate_reads_them():
    assert BIN.is_file(), f"{BIN} missing: run `cargo build --bin dualpath` (scripts/test_python.sh does)"
    run = subprocess.run([str(BIN), "validate", str(PREDICTIONS)], capture_output=True, text=True)
    verdicts = {}
    for line in run.stdout.splitlines():
        v = json.loads(line)
        if "id" in v:
            verdicts.setdefault(v["id"], v)
    outputs = {}
    for line in PREDICTIONS.read_text().splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(d, dict) and "output" in d:
            outputs.setdefault(d["id"], d["output"])
    checked = {"fast": 0, "slow": 0, "error": 0}
    for id_, v in verdicts.items():
        text = outputs[id_]
        error = v["error"] or ""
        if error.startswith("line "):
            with pytest.raises(dr.ParseError) as e:
                dr.parse_output(text)
            assert str(e.value) == error, id_
            assert isinstance(e.value, ValueError)
            assert error == (
                f"line {e.value.line} ({e.value.field}): {e.value.reason}"
                if e.value.field
                else f"line {e.value.line}: {e.value.reason}"
            )
            checked["error"] += 1
            continue
        out = dr.parse_output(text)
        if error.startswith("fast output"):
            assert out["form"] == "fast" and out["scot"] is None, id_
        else:
            assert out["form"] == "slow", id_
            assert out["action"] == out["scot"]["action"]
            assert set(out["scot"]) == set(dr.vocabularies()["slow_keys"])
        # The canonical text is what the runtime writes; it parses to the same value.
        assert dr.parse_output(out["canonical"]) == out
        checked[out["form"]] += 1
    assert all(n > 0 for n in checked.values()), checked


def test_parse_output_gives_the_scot_fields():
    scot = next(json.loads(l)["scot"] for l in LABELS.read_text().splitlines() if l.startswith('{"id": "c001"'))
    out = dr.parse_output(scot)
    assert out["canonical"] == scot
    s = out["scot"]
    v = dr.vocabularies()
    assert s["environment"]["weather"] in v["weather"]
    assert all(o["class"] in v["object_class"] for o in s["critical_objects"])
    assert s["lanes"]["left"] in v["side_lane"] and s["lanes"]["current"] in v["current_lane"]
    assert all(verb in v["verb"] for verb in s["intention"])
    assert isinstance(s["reasoning"], str) and 0 < len(s["reasoning"]) <= dr.MAX_REASONING_CHARS
    assert len(s["critical_objects"]) <= dr.MAX_CRITICAL_OBJECTS


def test_every_action_line_round_trips():
    v = dr.vocabularies()
    n = 0
    for lateral in v["lateral"]:
        for longitudinal in v["longitudinal"]:
            line = dr.action_line(lateral, longitudinal)
            assert line == f"action: lateral={lateral}; longitudinal={longitudinal}"
            out = dr.parse_output(line)
            assert out == {
                "form": "fast",
                "action": {"lateral": lateral, "longitudinal": longitudinal},
                "scot": None,
                "canonical": line,
            }
            n += 1
    assert n == 12
    # The parser's whitespace leniency: blank lines, `\r\n`, spaces around separators.
    out = dr.parse_output("\n  action : lateral = left ;longitudinal=stop \r\n\n")
    assert out["canonical"] == "action: lateral=left; longitudinal=stop"


def test_vocabularies_are_the_runtimes():
    v = dr.vocabularies()
    assert v["lateral"] == ["straight", "left", "right"]
    assert v["longitudinal"] == ["keep", "accelerate", "decelerate", "stop"]
    assert v["slow_keys"] == ["environment", "critical_objects", "lanes", "intention", "reasoning", "action"]
    assert v["decode_path"] == ["fast", "slow"]
    # The slow prompt names the six lines in the same order.
    assert ", ".join(v["slow_keys"]) in dr.render_prompt("slow", *EGO, "left", 1)
    # The fast prompt lists the action vocabularies.
    fast = dr.render_prompt("fast", *EGO, "left", 1)
    assert f"lateral=<{'|'.join(v['lateral'])}>; longitudinal=<{'|'.join(v['longitudinal'])}>" in fast
    # A fresh dict each call: a caller's edit does not leak into the next.
    v["lateral"].append("up")
    assert dr.vocabularies()["lateral"] == ["straight", "left", "right"]


def test_parse_errors_name_the_line_and_field():
    with pytest.raises(dr.ParseError) as e:
        dr.parse_output("action: lateral=up; longitudinal=stop")
    assert (e.value.line, e.value.field) == (1, "action.lateral")
    assert "unknown lateral value `up`; expected one of: straight, left, right" in str(e.value)
    with pytest.raises(dr.ParseError) as e:
        dr.parse_output("   \n")
    assert (e.value.line, e.value.field, str(e.value)) == (1, "", "line 1: empty output")
    # A fast line followed by more text is neither form.
    with pytest.raises(dr.ParseError, match="text after the `action` line"):
        dr.parse_output("action: lateral=left; longitudinal=stop\nmore")


@pytest.mark.parametrize(
    "call, error, match",
    [
        (lambda: dr.render_prompt("medium", *EGO, "left", 1), ValueError, "kind `medium` is not a decoder; expected one of: fast, slow"),
        (lambda: dr.render_prompt("fast", float("nan"), 0.0, 0.0, "left", 1), ValueError, "speed_mps = NaN is not a finite number"),
        (lambda: dr.render_prompt("fast", 0.0, 0.0, float("inf"), "left", 1), ValueError, "yaw_rate_rps = inf is not a finite number"),
        (lambda: dr.render_prompt("fast", *EGO, "left", -1), ValueError, "image_tokens = -1 is negative"),
        (lambda: dr.render_prompt("fast", "8.2", 0.0, 0.0, "left", 1), TypeError, "speed_mps"),
        (lambda: dr.render_prompt("fast", *EGO, None, 1), TypeError, "command"),
        (lambda: dr.render_prompt("fast", *EGO, "left", 1, template_path="/nonexistent/fast.txt"), OSError,
         "/nonexistent/fast.txt: cannot read the prompt template"),
        (lambda: dr.chat_messages("slow", *EGO, "left", template_path="/nonexistent/slow.txt"), OSError,
         "/nonexistent/slow.txt"),
        (lambda: dr.action_line("up", "stop"), ValueError, "unknown lateral value `up`; expected one of: straight, left, right"),
        (lambda: dr.action_line("left", "brake"), ValueError,
         "unknown longitudinal value `brake`; expected one of: keep, accelerate, decelerate, stop"),
        (lambda: dr.parse_output(None), TypeError, "text"),
    ],
)
def test_bad_input_names_what_is_wrong(call, error, match):
    with pytest.raises(error, match=match.replace("(", r"\(").replace(")", r"\)")):
        call()


def test_bad_template_files_are_named(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("no placeholders")
    with pytest.raises(ValueError, match=r"bad.txt: prompt template lacks \{image\}"):
        dr.render_prompt("fast", *EGO, "left", 1, template_path=bad)
    twice = tmp_path / "twice.txt"
    twice.write_text((ROOT / "configs" / "prompts" / "fast.txt").read_text() + "{image}")
    with pytest.raises(ValueError, match=r"twice.txt: prompt template must have exactly one \{image\}"):
        dr.render_prompt("fast", *EGO, "left", 1, template_path=twice)
    # Rendering needs only the placeholders; chat messages need the Qwen chat layout too.
    plain = tmp_path / "plain.txt"
    plain.write_text("{image} {speed_mps} {accel_mps2} {yaw_rate_rps} {command}")
    assert dr.render_prompt("fast", 1.0, 0.0, 0.0, "left", 0, template_path=plain) == (
        "<|vision_start|><|vision_end|> 1.000 0.000 0.000 left"
    )
    with pytest.raises(ValueError, match="plain.txt: prompt template is not in the Qwen chat layout"):
        dr.chat_messages("fast", 1.0, 0.0, 0.0, "left", template_path=plain)
