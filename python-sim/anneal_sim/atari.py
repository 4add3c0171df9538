"""Atari preprocessing on the sidecar: env kwargs ``"preprocess": "dqn"`` (PROTOCOL.md, "Atari").

With ``{"preprocess": "dqn", ...}`` an ALE id such as ``ALE/Pong-v5`` is built as

    AtariPreprocessing(gymnasium.make(env_id, frameskip=1, **rest),
                       noop_max=30, frame_skip=4, screen_size=84,
                       terminal_on_life_loss=False, grayscale_obs=True, scale_obs=False)

i.e. gymnasium's own wrapper with the Nature-DQN / discrete-BCQ settings: up to 30 no-op
actions at reset, 4 emulator frames per step with the max over the last two, grayscale,
84 × 84 (``cv2.INTER_AREA``), no termination on life loss, u8 frames. ALE v5 keeps its sticky
actions (``repeat_action_probability=0.25``) unless the kwargs say otherwise. The observation
space is ``Box(0, 255, (84, 84), uint8)``, one frame per env and step; frames are stacked by
the consumer (the Rust side's ``anneal_datasets::frames::FrameStacker``), never here.

``rest`` (the other kwargs) go to ``gymnasium.make`` as usual; ``max_episode_steps`` there
counts emulator frames, since the TimeLimit wraps the frameskip-1 env (and the reset no-ops
count too).
"""

from __future__ import annotations

from typing import Any

#: The known values of the ``preprocess`` kwarg.
KNOWN = ("dqn",)

#: ``gymnasium.wrappers.AtariPreprocessing`` arguments of ``"preprocess": "dqn"``.
DQN_ARGS: dict[str, Any] = dict(
    noop_max=30,
    frame_skip=4,
    screen_size=84,
    terminal_on_life_loss=False,
    grayscale_obs=True,
    scale_obs=False,
)

#: Side of a preprocessed frame.
SIDE = 84


class PreprocessError(ValueError):
    """A ``preprocess`` kwarg that cannot be honoured (the sidecar reports it at start-up)."""


def split_kwargs(env_id: str, kwargs: dict[str, Any]) -> tuple[str | None, dict[str, Any]]:
    """Pops ``preprocess`` from (a copy of) ``kwargs``; checks it against ``env_id``.

    Returns ``(preprocess or None, remaining kwargs)``. Raises :class:`PreprocessError` for an
    unknown value, for ``"dqn"`` on an env that is not an ALE env, and for a ``frameskip``
    kwarg alongside it (the preprocessing does the frame skipping itself).
    """
    rest = dict(kwargs)
    if "preprocess" not in rest:
        return None, rest
    pre = rest.pop("preprocess")
    if pre not in KNOWN:
        raise PreprocessError(
            f"unknown preprocess value {pre!r} in the env kwargs (known: {', '.join(map(repr, KNOWN))})"
        )
    if not is_ale_id(env_id):
        raise PreprocessError(f"preprocess {pre!r} needs an Atari (ALE) env id such as 'ALE/Pong-v5', got '{env_id}'")
    if "frameskip" in rest:
        raise PreprocessError(
            f"preprocess {pre!r} skips frames itself (4 per step, over an env made with frameskip=1); "
            f"remove 'frameskip' from the env kwargs (got {rest['frameskip']!r})"
        )
    return pre, rest


def is_ale_id(env_id: str) -> bool:
    """True for ids that gymnasium makes with ale-py's ``AtariEnv`` (``ALE/...``, and the
    older ``PongNoFrameskip-v4`` style ids that ale-py also registers)."""
    if env_id.startswith("ALE/"):
        return True
    import gymnasium

    try:
        import ale_py
    except ImportError:
        return False
    gymnasium.register_envs(ale_py)
    try:
        spec = gymnasium.spec(env_id)
    except Exception:
        return False
    ep = spec.entry_point
    module = ep if isinstance(ep, str) else getattr(ep, "__module__", "")
    return str(module).startswith("ale_py")


def make(env_id: str, preprocess: str, **make_kwargs: Any):
    """The preprocessed env: ``AtariPreprocessing(gymnasium.make(env_id, frameskip=1, ...))``.

    ``make_kwargs`` go to ``gymnasium.make`` (e.g. ``disable_env_checker``,
    ``max_episode_steps``, ``repeat_action_probability``). Call :func:`split_kwargs` first.
    """
    if preprocess not in KNOWN:
        raise PreprocessError(f"unknown preprocess value {preprocess!r} (known: {', '.join(map(repr, KNOWN))})")
    import ale_py
    import gymnasium
    from gymnasium.wrappers import AtariPreprocessing

    gymnasium.register_envs(ale_py)
    env = gymnasium.make(env_id, frameskip=1, **make_kwargs)
    return AtariPreprocessing(env, **DQN_ARGS)
