"""Every TensorDict key used by ``ppl_rl``, in one place.

Keys follow TorchRL's conventions: observations live under ``"observation"``,
the next step under ``"next"`` (added by TorchRL itself), and per-step flags
(``done``, ``terminated``, ``truncated``) at the root.

Nested keys are tuples, as TensorDict expects.
The environment-facing keys are TorchRL's own VLA schema (``torchrl.data.vla.schema``:
``("observation", "image")``, ``("observation", "state")``, ``"language_instruction"``,
``"action"``), imported from there so a TorchRL VLA policy or dataset tool reads our
TensorDicts unchanged.
"""

from __future__ import annotations

from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

# --- environment ----------------------------------------------------------
OBSERVATION = "observation"
#: Agent-view camera image, uint8 ``[3, H, W]`` (channels first). TorchRL's schema allows
#: ``IMAGE_KEY`` to be a sub-tensordict keyed by camera name; ours is, with one camera.
IMAGE = (*IMAGE_KEY, "agentview") if isinstance(IMAGE_KEY, tuple) else (IMAGE_KEY, "agentview")
#: Low-dimensional state, float32 ``[S]``: gripper position (3), gripper width (1),
#: then a fixed slot per object of the suite (position (3) + yaw as sin/cos (2)),
#: then articulated joints (drawer slide, button).
STATE = STATE_KEY
#: Optical flow from the previous frame to this one, float32 ``[2, H, W]`` (dx, dy in pixels).
FLOW = (OBSERVATION, "flow")
#: Natural-language instruction of the episode (``NonTensor`` string).
INSTRUCTION = INSTRUCTION_KEY
#: Index of the skill inside its suite (int64 ``[1]``); bookkeeping only, never a policy input
#: for the prompt-based methods.
SKILL_ID = "skill_id"
ACTION = ACTION_KEY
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
#: The pool's map of the normalised state ``W = sum_m alpha_m O_m``, float32 ``[S, S]``: the policy
#: reads ``s + W s`` (``prompt.state_map``).
PROMPT_STATE_MAP = "prompt_state_map"
#: The pool's map of the condition tokens ``W = sum_m alpha_m T_m``, float32 ``[D, D]``: the
#: transformer's condition MLP reads ``c + W c`` of every observation and text token ``c``
#: (``prompt.token_map``).
PROMPT_TOKEN_MAP = "prompt_token_map"
#: The pool's weight deltas of the decoder layers' self-attention projections (``prompt.delta_rank``),
#: factored: ``DOWN`` float32 ``[L, 4, D, K]`` (the components' down factors scaled by their
#: weights), ``UP`` ``[L, 4, K, D]``; projection ``t`` of layer ``l`` reads ``W x + UP (DOWN x)``
#: (:data:`~ppl_rl.modules.prompt_pool.DELTA_TARGETS`). ``K = 0``: no change.
PROMPT_DELTA_DOWN = "prompt_delta_down"
PROMPT_DELTA_UP = "prompt_delta_up"
#: Full predicted action chunk, float32 ``[horizon, A]``.
ACTION_CHUNK = ACTION_CHUNK_KEY
#: Boolean ``[horizon]``: True where a window's action step is padding past the episode end.
ACTION_IS_PAD = ACTION_IS_PAD_KEY
#: The scripted expert's intended action before its exploration noise, float32 ``[A]`` (DART-style
#: labels: the noisy ``ACTION`` is executed, this one can be learned; ``data.action_label=clean``).
EXPERT_ACTION = "expert_action"
#: Observation history for the diffusion actor, ``[n_obs_steps, S]``.
STATE_HISTORY = (OBSERVATION, "state_history")
#: Image history for a diffusion actor that reads images, uint8 ``[n_obs_steps, 3, H, W]``.
IMAGE_HISTORY = (OBSERVATION, "image_history")
#: The image history through a frozen image encoder, float32 ``[n_obs_steps, D]``: what a training
#: batch holds in place of ``IMAGE_HISTORY`` in a stage that trains nothing of the encoder
#: (:meth:`ppl_rl.data.dataset.DemoDataset.cache_image_features`).
IMAGE_FEATURES = (OBSERVATION, "image_features")
#: Diffusion noise ``[B, horizon, A]`` and timesteps int64 ``[B]`` of a training batch, when the
#: caller draws them (data-parallel training draws them for the global batch and gives each
#: process its rows); absent, the loss draws them itself.
DIFFUSION_NOISE = ("diffusion", "noise")
DIFFUSION_TIMESTEP = ("diffusion", "timestep")

# --- evaluation -----------------------------------------------------------
#: Seed of the initial state of the running evaluation episode, int64 ``[1]``; written by
#: :class:`ppl_rl.evaluation.EpisodeSeeder` so every episode names its initial state.
EPISODE_SEED = "episode_seed"
#: Control steps taken so far in the running evaluation episode, int64 ``[1]`` (a
#: ``torchrl.envs.StepCounter`` of the evaluation engine); with :data:`EPISODE_SEED` it names the
#: draw of the episode's noise stream a chunk planner samples from.
EPISODE_STEP = "episode_step"
#: True at the first step of an episode, bool ``[1]``; written by ``torchrl.envs.InitTracker``
#: (its default key), read by the rollout actor to re-plan.
IS_INIT = "is_init"
