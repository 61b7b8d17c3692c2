"""The training-window schema shared by the data pipeline, the PSR encoder and PSR-VLA.

One window is taken at step t of an episode (paper Sec. III-A, "Problem Formulation"). Every key, its
shape and dtype (per example; a batch adds a leading `B`). `h` = history frames, `k` = action horizon,
`p` = prediction horizon (paper: h = 12, p = k = 30), `A` = the model's action dimension (pi0.5: 32),
`C_ft` = F/T channels (paper 12), `C_eff` = joint-effort channels (paper 20), `J` = raw joint count.

Sensor history (frames t-h+1..t; frames before the episode start are *masked*, never silently zero):
    ft_history              float32[h, C_ft]    normalized F/T
    joint_state_history     float32[h, A]       normalized joint state, padded from J to A
    joint_effort_history    float32[h, C_eff]   normalized joint effort
    history_mask            bool[h]             True where the frame exists (t-h+1+i >= 0)
    joint_mask              bool[A]             True on the J real joint dims (the "action mask")

Vision and language (pi0.5's observation):
    images/<cam>            uint8[H, W, 3] in the dataset; float32[224, 224, 3] in [-1, 1] for the model
    image_masks/<cam>       bool[]
    state                   float32[A]          normalized current joint state (enters pi0.5 via the prompt)
    tokenized_prompt        int32[L], tokenized_prompt_mask bool[L]

Targets:
    actions                 float32[k, A]       normalized action chunk t..t+k-1, padded to A
    action_mask             bool[A]             True on the real action dims
    action_pad_mask         bool[k]             True where t+i is inside the episode
    future_ft               float32[p, C_ft]    F/T at t+1..t+p
    future_effort           float32[p, C_eff]   effort at t+1..t+p
    future_mask             bool[p]             True where t+1+i is inside the episode
    displacement            float32[A]          s_{t+p} - s_t, normalized with the task's displacement stats
                                                for p (key displacement_p{p}), padded to A
    displacement_mask       bool[A]             joint_mask, and False everywhere if t+p is past the end
    displacement_zero       float32[A]          normalize(0): zero displacement in that space (persistence)

Channel masks (per episode; encoder inputs and Stage-1 loss masks alike):
    ft_mask                 bool[C_ft]          True on real F/T channels (False: padded, e.g. a one-arm
                                                dataset's absent second wrist sensor; all False: no F/T)
    effort_mask             bool[C_eff]         True on real effort channels (sim: 14 of the paper's 20;
                                                all False: the dataset has no efforts)
A whole missing stream is its channel mask all False (the encoder then masks every F/T token); a missing
camera is `image_masks/<cam>` False. Masked channels are ignored bit for bit, whatever they hold.
"""

from __future__ import annotations

CAMERAS: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
"""pi0.5's camera order (head, left wrist, right wrist); prefix tokens follow it."""

HISTORY_KEYS: tuple[str, ...] = ("ft_history", "joint_state_history", "joint_effort_history", "history_mask", "joint_mask")
TARGET_KEYS: tuple[str, ...] = (
    "future_ft",
    "future_effort",
    "future_mask",
    "displacement",
    "displacement_mask",
    "displacement_zero",
)
ACTION_KEYS: tuple[str, ...] = ("actions", "action_mask", "action_pad_mask")
CHANNEL_MASK_KEYS: tuple[str, ...] = ("ft_mask", "effort_mask")
