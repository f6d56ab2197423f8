"""Every TensorDict key used by ``ppl_rl``, in one place.

Keys follow TorchRL's conventions: observations live under ``"observation"``,
the next step under ``"next"`` (added by TorchRL itself), and per-step flags
(``done``, ``terminated``, ``truncated``) at the root.

Nested keys are tuples, as TensorDict expects.
"""

from __future__ import annotations

# --- environment ----------------------------------------------------------
OBSERVATION = "observation"
#: Camera image, uint8 ``[3, H, W]`` (channels first, as TorchRL pixel keys).
IMAGE = (OBSERVATION, "image", "agentview")
#: Low-dimensional state, float32 ``[S]``: gripper position (3), gripper width (1),
#: then a fixed slot per object of the suite (position (3) + yaw as sin/cos (2)),
#: then articulated joints (drawer slide, button).
STATE = (OBSERVATION, "state")
#: Optical flow from the previous frame to this one, float32 ``[2, H, W]`` (dx, dy in pixels).
FLOW = (OBSERVATION, "flow")
#: Natural-language instruction of the episode (``NonTensor`` string).
INSTRUCTION = "language_instruction"
#: Index of the skill inside its suite (int64 ``[1]``); bookkeeping only, never a policy input
#: for the prompt-based methods.
SKILL_ID = "skill_id"
ACTION = "action"
REWARD = "reward"
SUCCESS = "success"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"

# --- demonstrations -------------------------------------------------------
EPISODE = "episode"
STEP = "step"

# --- policy internals -----------------------------------------------------
#: Frozen text-encoder embedding of :data:`INSTRUCTION`, float32 ``[Dt]``.
TEXT_EMBEDDING = "text_embedding"
#: Motion-aware prompt query ``q = f_prompt(E_text, Phi(flow))``, float32 ``[Dq]``.
PROMPT_QUERY = "prompt_query"
#: Prefix prompt for every self-attention layer, float32 ``[n_layers, Lp, D]``.
PROMPT = "prompt"
#: Pool weights ``alpha``, float32 ``[M]``.
PROMPT_WEIGHTS = "prompt_weights"
#: Full predicted action chunk, float32 ``[horizon, A]``.
ACTION_CHUNK = "action_chunk"
#: Observation history for the diffusion actor, ``[n_obs_steps, S]``.
STATE_HISTORY = (OBSERVATION, "state_history")
