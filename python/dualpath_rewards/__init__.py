"""Verifiable GRPO rewards over S-CoT v1.1, for TRL.

Every reward is computed in Rust by ``dualpath_rewards::score`` (shared/rewards),
the same code ``dualpath reward`` runs; this package only turns completions into
text and shapes results. docs/rewards.md writes out every formula.

The module also carries the S-CoT text contract of the Rust runtime
(shared/scot), so a Python trainer renders and reads text exactly as the
runtime does and keeps no copy of its own:

    render_prompt(kind, speed_mps, accel_mps2, yaw_rate_rps, command, image_tokens,
                  template_path=None) -> str   (the decoder prompt, configs/prompts/<kind>.txt)
    chat_messages(kind, speed_mps, accel_mps2, yaw_rate_rps, command, image=None,
                  template_path=None) -> list[dict]   (the same prompt as chat messages)
    parse_output(text) -> dict   (the strict parser; raises ParseError)
    action_line(lateral, longitudinal) -> str   (the fast output)
    vocabularies() -> dict[str, list[str]]   (every closed vocabulary, and `slow_keys`)

    score(label_json, completion, mode=None)  -> dict  (the `dualpath reward` line)
    score_batch(labels, completions, modes=None) -> list[dict]  (without the GIL)
    Rewards(labels_path=None, config_path=None)   a scorer with a labels file
    make_reward_funcs(labels_path=None, config_path=None) -> [r_base, r_logic, r_risk]
    make_total_reward(labels_path=None, config_path=None) -> reward

A completion is a string, or TRL's conversational form
``[{"role": "assistant", "content": str}]``. An empty string is a valid (if
unparseable) output and scores the format penalty; a completion that is not
text raises ``TypeError``, bad data (label not JSON, unknown id, an empty
conversation) raises ``ValueError``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Callable, Optional

from . import _native
from ._native import (
    DEFAULT_CONFIG_TOML,
    MAX_CRITICAL_OBJECTS,
    MAX_REASONING_CHARS,
    ParseError,
    Scorer,
    action_line,
    render_prompt,
    vocabularies,
)

__all__ = [
    "DEFAULT_CONFIG_TOML",
    "MAX_CRITICAL_OBJECTS",
    "MAX_REASONING_CHARS",
    "ParseError",
    "Rewards",
    "Scorer",
    "action_line",
    "chat_messages",
    "completion_text",
    "make_reward_funcs",
    "make_total_reward",
    "parse_output",
    "render_prompt",
    "score",
    "score_batch",
    "vocabularies",
]


def parse_output(text: str) -> dict:
    """A decoder output read by the runtime's strict parser (``dualpath_scot::parse_output``):
    ``{"form": "fast" | "slow", "action": {"lateral", "longitudinal"}, "scot": dict | None,
    "canonical": str}``, where ``scot`` holds the six lines' fields (``environment``,
    ``critical_objects``, ``lanes``, ``intention``, ``reasoning``, ``action``) and
    ``canonical`` is the text as the runtime writes it. A text that is neither form raises
    ``ParseError`` (a ``ValueError``) with ``line``, ``field`` and ``reason``."""
    return json.loads(_native.parse_output_json(text))


def chat_messages(
    kind: str,
    speed_mps: float,
    accel_mps2: float,
    yaw_rate_rps: float,
    command: str,
    image: Any = None,
    template_path: Optional[str] = None,
) -> list[dict]:
    """The prompt of ``render_prompt`` as chat messages for trainers that apply the
    checkpoint's chat template (TRL): ``[{"role": str, "content": [{"type": "text",
    "text": str} | {"type": "image", "image": image}]}]``. The Qwen chat template with
    ``add_generation_prompt=True`` renders them to ``render_prompt(..., image_tokens=1)``;
    ``image`` (a path or a PIL image) goes into the image part as given."""
    messages = _native.chat_messages(kind, speed_mps, accel_mps2, yaw_rate_rps, command, template_path)
    return [
        {
            "role": role,
            "content": [
                {"type": "text", "text": text} if part_type == "text" else {"type": "image", "image": image}
                for part_type, text in parts
            ],
        }
        for role, parts in messages
    ]


def completion_text(completion: Any, index: Optional[int] = None) -> str:
    """The text of one completion: a ``str``, or the content of the last
    message of a conversational completion, which must be the assistant's."""
    where = "completion" if index is None else f"completion {index}"
    if isinstance(completion, str):
        return completion
    if isinstance(completion, (list, tuple)):
        if not completion:
            raise ValueError(f"{where}: an empty conversation (no assistant message)")
        message = completion[-1]
        if not isinstance(message, dict):
            raise TypeError(f"{where}: a conversation message is {type(message).__name__}, not a dict")
        if message.get("role") != "assistant":
            raise ValueError(f"{where}: the last message's role is {message.get('role')!r}, not 'assistant'")
        content = message.get("content")
        if isinstance(content, str):
            return content
        # Multimodal chat templates give content as parts: keep the text parts.
        if isinstance(content, list) and all(
            isinstance(p, dict) and p.get("type") == "text" and isinstance(p.get("text"), str) for p in content
        ):
            return "".join(p["text"] for p in content)
        raise TypeError(
            f"{where}: the assistant message's content is {type(content).__name__}, "
            "not str (or a list of {'type': 'text', 'text': str} parts)"
        )
    raise TypeError(
        f"{where} is {type(completion).__name__}, not str or a conversational list "
        "[{'role': 'assistant', 'content': str}]"
    )


def _label_text(label: Any, index: Optional[int] = None) -> str:
    where = "label" if index is None else f"label {index}"
    if isinstance(label, str):
        return label
    if isinstance(label, dict):
        return json.dumps(label)
    raise TypeError(f"{where} is {type(label).__name__}, not a JSON str (a labels-file line) or a dict")


def _mode(mode: Any, index: Optional[int] = None) -> Optional[str]:
    if mode is None or isinstance(mode, str):
        return mode
    where = "mode" if index is None else f"mode {index}"
    raise TypeError(f"{where} is {type(mode).__name__}, not 'fast', 'slow' or None")


class Rewards:
    """A scorer: the configuration (the shipped configs/rewards.toml unless
    ``config_path``) and, optionally, a labels file to look ids up in."""

    def __init__(self, labels_path: Optional[str] = None, config_path: Optional[str] = None):
        self._scorer = Scorer(
            config_path=None if config_path is None else str(config_path),
            labels_path=None if labels_path is None else str(labels_path),
        )

    @property
    def weights(self) -> list[float]:
        """``[1.0, w_logic, w_risk]``: the weights of R_base, R_logic, R_risk."""
        return list(self._scorer.weights)

    def _columns(
        self,
        completions: Sequence[Any],
        labels: Optional[Sequence[Any]],
        ids: Optional[Sequence[Any]],
        modes: Optional[Sequence[Any]],
    ) -> dict:
        n = len(completions)
        for name, column in (("label", labels), ("id", ids), ("mode", modes)):
            if column is not None and len(column) != n:
                raise ValueError(f"`{name}` has {len(column)} entries for {n} completions")
        if labels is None and ids is None:
            raise ValueError("each completion needs its label: give `label` (label JSON) or `id` (with labels_path)")
        return {
            "texts": [completion_text(c, i) for i, c in enumerate(completions)],
            "labels": None if labels is None else [_label_text(x, i) for i, x in enumerate(labels)],
            "ids": None if ids is None else [None if x is None else str(x) for x in ids],
            "modes": None if modes is None else [_mode(x, i) for i, x in enumerate(modes)],
        }

    def score(self, completion: Any, label: Any = None, id: Optional[str] = None, mode: Optional[str] = None) -> dict:
        """The score of one completion, as `dualpath reward` writes it."""
        return self.score_batch(
            [completion],
            labels=None if label is None else [label],
            ids=None if id is None else [id],
            modes=[mode],
        )[0]

    def score_batch(
        self,
        completions: Sequence[Any],
        labels: Optional[Sequence[Any]] = None,
        ids: Optional[Sequence[Any]] = None,
        modes: Optional[Sequence[Any]] = None,
    ) -> list[dict]:
        """Scores many completions in one call without the GIL."""
        lines = self._scorer.score_json(**self._columns(completions, labels, ids, modes))
        return [json.loads(line) for line in lines]

    def weighted_terms(
        self,
        completions: Sequence[Any],
        labels: Optional[Sequence[Any]] = None,
        ids: Optional[Sequence[Any]] = None,
        modes: Optional[Sequence[Any]] = None,
    ) -> list[tuple[float, float, float, float]]:
        """``(R_base, w_logic R_logic, w_risk R_risk, total)`` per completion."""
        return self._scorer.weighted_terms(**self._columns(completions, labels, ids, modes))

    def _trl(self, pick: int, name: str) -> Callable[..., list[float]]:
        def reward(prompts=None, completions=None, **columns) -> list[float]:
            if completions is None:
                raise ValueError(f"{name}: no `completions`")
            terms = self.weighted_terms(
                completions, labels=columns.get("label"), ids=columns.get("id"), modes=columns.get("mode")
            )
            return [t[pick] for t in terms]

        reward.__name__ = reward.__qualname__ = name
        reward.__doc__ = (
            f"TRL reward function `{name}`: f(prompts, completions, **columns) -> list[float]. "
            "Each completion's label comes from the `label` column (label JSON) or the `id` "
            "column (looked up in labels_path); an optional `mode` column asks fast or slow."
        )
        return reward

    def reward_funcs(self) -> list[Callable[..., list[float]]]:
        """``[r_base, r_logic, r_risk]``, already weighted: their plain sum is the
        total, so leave TRL's ``reward_weights`` at its default (all 1.0)."""
        return [self._trl(0, "r_base"), self._trl(1, "r_logic"), self._trl(2, "r_risk")]

    def total_reward(self) -> Callable[..., list[float]]:
        """One TRL reward function returning the composite total."""
        return self._trl(3, "r_total")


_default: Optional[Rewards] = None


def _default_rewards() -> Rewards:
    global _default
    if _default is None:
        _default = Rewards()
    return _default


def score(label_json: Any, completion: Any, mode: Optional[str] = None) -> dict:
    """Scores one completion against one label (a labels-file line, or its dict)
    with the shipped configuration; returns the `dualpath reward` object."""
    return _default_rewards().score(completion, label=label_json, mode=mode)


def score_batch(
    label_jsons: Sequence[Any], completions: Sequence[Any], modes: Optional[Sequence[Any]] = None
) -> list[dict]:
    """Scores ``completions[i]`` against ``label_jsons[i]``, without the GIL."""
    return _default_rewards().score_batch(completions, labels=label_jsons, modes=modes)


def make_reward_funcs(labels_path: Optional[str] = None, config_path: Optional[str] = None) -> list:
    """``[r_base, r_logic, r_risk]`` TRL reward functions, weighted so that
    their sum is the total: ``GRPOTrainer(reward_funcs=make_reward_funcs(...))``."""
    return Rewards(labels_path=labels_path, config_path=config_path).reward_funcs()


def make_total_reward(labels_path: Optional[str] = None, config_path: Optional[str] = None):
    """One TRL reward function returning the composite total."""
    return Rewards(labels_path=labels_path, config_path=config_path).total_reward()
