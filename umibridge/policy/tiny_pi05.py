"""A π0.5 built offline: a locally written PaliGemma + action-expert folder and a matching ``PI05Config``.

LeRobot's stock ``PI05Policy`` (``lerobot.policies.pi05``) is trained, saved, reloaded and deployed
here unchanged; only the sizes of what it builds differ. The folder written by
:func:`build_tiny_paligemma` holds

* ``config.json``: a transformers ``PaliGemmaConfig`` (Gemma text model + SigLIP vision tower);
* ``action_expert/config.json``: a transformers ``GemmaConfig`` for the action expert;
* a byte-level BPE tokenizer trained on π0.5's own prompts (``Task: ..., State: 0 .. 255;`` then ``Action:``),
  which the config's ``text_tokenizer_name`` names instead of ``google/paligemma-3b-pt-224``.

Why a patch, and the only one (:func:`umibridge.lerobot_compat.pi05_sizes_from_folder`, with every
other reach into LeRobot): unlike SmolVLA, whose VLM is read
from ``vlm_model_name`` with ``AutoConfig``, LeRobot 0.7.1 builds π0.5 at fixed sizes. ``PI05Config``
accepts only ``paligemma_variant`` / ``action_expert_variant`` in {"gemma_300m", "gemma_2b"}
(``__post_init__`` raises otherwise), ``PI05Pytorch`` maps them through the module function
``get_gemma_config`` (1024 / 2048 wide, 18 layers), and ``PaliGemmaWithExpertModel.__init__`` hard-codes
the rest: a 257,152-token vocabulary for both Gemmas, SigLIP so400m (1152 wide, 27 layers, MLP 4304)
and a 2048-wide projector (so even ``gemma_300m`` as the VLM does not run). No config field or
variant gives smaller sizes; the one stock build that runs has 4.14 B parameters. While the context manager
is active, the three names that build those sizes in ``lerobot.policies.pi05.modeling_pi05`` read the
folder instead: ``get_gemma_config`` returns the folder's Gemma sizes for the two stock variant
names, and the stock ``PaliGemmaForConditionalGenerationWithPiGemma`` / ``PiGemmaForCausalLM`` are
built from LeRobot's own config with only the hard-coded sizes (vocabulary, vision tower,
projector width) replaced. LeRobot's ``__init__`` logic (adaRMS, activations, dtypes, frozen parts)
runs as it is, and the module tree and state-dict keys are the stock ones. The patch is needed
wherever the model is *built*, i.e. also for ``PI05Policy.from_pretrained`` of a tiny folder:
:func:`pi05_sizes_for` picks it from the config (``umibridge.policy.adapters.make_policy``, the
trainer and ``umibridge deploy`` use it). A config that does not name such a folder (``lerobot/pi05_base``)
builds the stock sizes.

:data:`TINY_PI05`: Gemma VLM 64 wide / MLP 128, action expert 32 wide / MLP 64, 2 layers each, 8 heads
of 8 (LeRobot's joint attention reshapes to 8 heads), 1 KV head; SigLIP 32 wide / 2 layers / 2 heads,
28x28 images, patch 14 -> 4 tokens per image; the tokenizer's vocabulary (599 rows for the default tasks):
243,552 parameters. :data:`PI05_BASE`: the sizes LeRobot builds by default (``lerobot/pi05_base``'s architecture,
4.14 B parameters), for reference.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from umibridge.lerobot_compat import (
    ACTION_EXPERT_VARIANT,
    EXPERT_DIR,
    PALIGEMMA_VARIANT,
)

PI05_ATTENTION_HEADS = 8
"""LeRobot's joint VLM + expert attention reshapes its output to ``8 * head_dim``: both Gemmas need 8 heads."""
SPECIAL_TOKENS = ("<pad>", "<eos>", "<bos>", "<unk>")  # Gemma's ids 0..3: pad_token_id 0, eos 1, bos 2 as GemmaConfig
DEFAULT_TASKS = (
    "pick up the cup and place it on the coaster",
    "put the snack in the tray",
    "wipe the stain off the table",
    "fold the shirt",
    "sort the produce into the bins",
)
STATE_BINS = 256
"""π0.5's processor writes the normalised state into the prompt as bins 0..255
(``Pi05PrepareStateTokenizerProcessorStep``)."""


@dataclass(frozen=True)
class Pi05Sizes:
    """Sizes of π0.5's PaliGemma (Gemma text model + SigLIP tower) and its Gemma action expert.

    Attributes:
        vlm_width: width of the PaliGemma text model (H_t, the prefix the regularizer reads).
        vlm_mlp: its MLP width.
        expert_width: width of the action expert.
        expert_mlp: its MLP width.
        depth: layers of each Gemma (LeRobot runs them layer by layer together: equal depth).
        head_dim: attention head width of both (their queries, keys and values are concatenated).
        kv_heads: key/value heads of both.
        vocab: embedding rows; None = the local tokenizer's vocabulary.
        vision_width: SigLIP width.
        vision_mlp: SigLIP MLP width.
        vision_layers: SigLIP depth.
        vision_heads: SigLIP heads.
        image_size: the square image side (``PI05Config.image_resolution``; π0.5 resizes with padding to it).
        patch_size: SigLIP patch side.
    """

    vlm_width: int
    vlm_mlp: int
    expert_width: int
    expert_mlp: int
    depth: int
    head_dim: int
    kv_heads: int
    vocab: int | None
    vision_width: int
    vision_mlp: int
    vision_layers: int
    vision_heads: int
    image_size: int
    patch_size: int

    @property
    def image_tokens(self) -> int:
        """Prefix tokens per image: ``(image_size / patch_size)^2`` (PaliGemma has no pixel shuffle)."""
        return (self.image_size // self.patch_size) ** 2


TINY_PI05 = Pi05Sizes(vlm_width=64, vlm_mlp=128, expert_width=32, expert_mlp=64, depth=2, head_dim=8, kv_heads=1,
                      vocab=None, vision_width=32, vision_mlp=64, vision_layers=2, vision_heads=2, image_size=28,
                      patch_size=14)
PI05_BASE = Pi05Sizes(vlm_width=2048, vlm_mlp=16384, expert_width=1024, expert_mlp=4096, depth=18, head_dim=256,
                      kv_heads=1, vocab=257152, vision_width=1152, vision_mlp=4304, vision_layers=27, vision_heads=16,
                      image_size=224, patch_size=14)
TINY_TOKENIZER_MAX_LENGTH = 48
"""Prompt tokens of the tiny π0.5 (``PI05Config.tokenizer_max_length``, 200 in LeRobot): a 20-D state prompt
takes ~35 with the local tokenizer (each bin is one token), so nothing is truncated."""


def pi05_prompts(tasks: Iterable[str]) -> list[str]:
    """Tokenizer training text: π0.5's prompt of each task with every state bin, in the processor's format."""
    bins = " ".join(str(b) for b in range(STATE_BINS))
    prompts = []
    for task in tasks:
        cleaned = task.strip().replace("_", " ").replace("\n", " ")  # as Pi05PrepareStateTokenizerProcessorStep
        prompts += [f"Task: {cleaned}, State: {bins};\nAction: ", f"Task: {cleaned};\nAction: "]
    return prompts


def build_tiny_paligemma(folder: str | Path, corpus: Iterable[str] = DEFAULT_TASKS, vocab_size: int = 1024,
                         sizes: Pi05Sizes = TINY_PI05) -> Path:
    """Write a random-size PaliGemma + action-expert config and a BPE tokenizer for π0.5 into ``folder``.

    Args:
        folder: where to write (``config.json``, ``action_expert/config.json``, tokenizer files).
        corpus: the task instructions; the tokenizer is trained on π0.5's prompts of them (:func:`pi05_prompts`).
        vocab_size: BPE vocabulary size (at most; the merges a small corpus offers may end before).
        sizes: the model's sizes (pass the same to :func:`tiny_pi05_config`).

    Returns:
        ``folder``, usable as ``PI05Config.text_tokenizer_name`` (:func:`tiny_pi05_config`).

    Raises:
        ValueError: sizes LeRobot's π0.5 cannot run (see :data:`PI05_ATTENTION_HEADS`), or an image side
            that is not a multiple of the patch.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import GemmaConfig, PaliGemmaConfig, PreTrainedTokenizerFast, SiglipVisionConfig

    if sizes.image_size % sizes.patch_size or sizes.vision_width % sizes.vision_heads:
        raise ValueError(f"image side {sizes.image_size} must be a multiple of the patch {sizes.patch_size}, and "
                         f"the vision width {sizes.vision_width} of its heads {sizes.vision_heads}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bpe = Tokenizer(models.BPE(unk_token="<unk>"))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS),
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    bpe.train_from_iterator(pi05_prompts(corpus), trainer)
    bos = bpe.token_to_id("<bos>")
    bpe.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", bos)])  # as Gemma
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>",
                                        unk_token="<unk>")
    tokenizer.save_pretrained(folder)
    vocab = max(len(tokenizer), sizes.vocab or 0)
    special = {"pad_token_id": tokenizer.pad_token_id, "eos_token_id": tokenizer.eos_token_id, "bos_token_id": bos}
    text = GemmaConfig(vocab_size=vocab, hidden_size=sizes.vlm_width, intermediate_size=sizes.vlm_mlp,
                       num_hidden_layers=sizes.depth, num_attention_heads=PI05_ATTENTION_HEADS,
                       num_key_value_heads=sizes.kv_heads, head_dim=sizes.head_dim, **special)
    vision = SiglipVisionConfig(hidden_size=sizes.vision_width, intermediate_size=sizes.vision_mlp,
                                num_hidden_layers=sizes.vision_layers, num_attention_heads=sizes.vision_heads,
                                image_size=sizes.image_size, patch_size=sizes.patch_size, vision_use_head=False)
    # image_token_index one past the vocabulary, as LeRobot's (257152 of 257152): π0.5 embeds images itself
    PaliGemmaConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), projection_dim=sizes.vlm_width,
                    hidden_size=sizes.vlm_width, vocab_size=vocab, image_token_index=vocab).save_pretrained(folder)
    GemmaConfig(vocab_size=vocab, hidden_size=sizes.expert_width, intermediate_size=sizes.expert_mlp,
                num_hidden_layers=sizes.depth, num_attention_heads=PI05_ATTENTION_HEADS,
                num_key_value_heads=sizes.kv_heads, head_dim=sizes.head_dim,
                **special).save_pretrained(folder / EXPERT_DIR)
    return folder


def tiny_pi05_config(
    folder: str | Path,
    image_keys: Sequence[str],
    state_dim: int = 20,
    action_dim: int = 20,
    chunk_size: int = 10,
    num_steps: int = 4,
    device: str = "cpu",
    image_size: int = TINY_PI05.image_size,
    tokenizer_max_length: int = TINY_TOKENIZER_MAX_LENGTH,
    train_vlm: bool = True,
    train_vision_encoder: bool = True,
):
    """A stock ``PI05Config`` for the tiny PaliGemma in ``folder`` with the given cameras and 20-D state/action.

    Build it with :func:`umibridge.policy.adapters.make_policy` (which enters :func:`pi05_sizes_for`).

    Args:
        folder: a folder from :func:`build_tiny_paligemma` (becomes ``text_tokenizer_name``).
        image_keys: LeRobot image feature keys (``observation.images.<role>``).
        state_dim: proprio state width (π0.5 writes it into the prompt, 256 bins per dimension).
        action_dim: action width.
        chunk_size: action chunk length (also ``n_action_steps``).
        num_steps: flow-matching denoising steps at inference (``num_inference_steps``).
        device: torch device string.
        image_size: the square image side (the folder's ``Pi05Sizes.image_size``).
        tokenizer_max_length: prompt tokens (padded and truncated to it).
        train_vlm: train PaliGemma (the paper trains every VLA parameter):
            :func:`umibridge.policy.adapters.set_trained_parts`.
        train_vision_encoder: train the SigLIP tower too.
    """
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    from umibridge.policy.adapters import set_trained_parts
    from umibridge.policy.tiny_smolvla import tiny_policy_fields

    config = PI05Config(
        paligemma_variant=PALIGEMMA_VARIANT,
        action_expert_variant=ACTION_EXPERT_VARIANT,
        text_tokenizer_name=str(Path(folder).expanduser().resolve()),  # absolute: the saved config names it
        tokenizer_max_length=tokenizer_max_length,
        image_resolution=(image_size, image_size),
        num_inference_steps=num_steps,
        **tiny_policy_fields(image_keys, image_size, state_dim, action_dim, chunk_size, device),
    )
    set_trained_parts(config, train_vlm=train_vlm, train_vision_encoder=train_vision_encoder)
    return config


__all__ = [
    "PI05_BASE",
    "TINY_PI05",
    "Pi05Sizes",
    "build_tiny_paligemma",
    "tiny_pi05_config",
]
