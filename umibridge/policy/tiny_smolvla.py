"""A SmolVLA built offline: a locally written SmolVLM folder and a matching ``SmolVLAConfig``.

SmolVLA builds its VLM from ``vlm_model_name`` with ``AutoConfig`` + ``AutoProcessor`` and, unless
``load_vlm_weights`` is set, random weights. Pointing ``vlm_model_name`` at a folder written here
gives a real SmolVLA with no hub access: the tests and the demo train, save and reload the stock
LeRobot class on the tiny one (~0.44 M parameters, 4 image tokens per 64x64 view).

:data:`TINY_VLM`: text Llama hidden 64 / 4 layers / 4 heads / 2 KV heads; vision SigLIP hidden 32 /
2 layers, 64x64 images, patch 16, pixel-shuffle scale 2 -> (64/16)^2 / 2^2 = 4 tokens per image.
:data:`SMOLVLM2_500M`: the sizes of SmolVLA's default VLM (``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``:
text 960 wide, 32 layers, 15 heads, 5 KV heads, vocabulary 49,280; SigLIP 768 wide, 12 layers, 512x512
images, scale 4 -> 64 tokens per image), random weights, for measuring costs at the real size.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class VlmSizes:
    """Sizes of a SmolVLM (Llama text model + SigLIP vision tower + pixel-shuffle connector).

    Attributes:
        text_hidden: width of the text model (its heads are ``text_hidden / text_heads`` wide).
        text_intermediate: its MLP width.
        text_layers: its depth (SmolVLA keeps the first ``num_vlm_layers``).
        text_heads: attention heads.
        text_kv_heads: key/value heads.
        text_vocab: embedding rows; None = the local tokenizer's vocabulary. Rows beyond it are never
            looked up, so they change the parameter count, not the compute.
        vision_hidden: width of the vision tower.
        vision_intermediate: its MLP width.
        vision_layers: its depth.
        vision_heads: its attention heads.
        image_size: the square image side the tower sees (SmolVLA pads and resizes to it).
        patch_size: vision patch side.
        scale_factor: pixel-shuffle factor of the connector.
    """

    text_hidden: int
    text_intermediate: int
    text_layers: int
    text_heads: int
    text_kv_heads: int
    text_vocab: int | None
    vision_hidden: int
    vision_intermediate: int
    vision_layers: int
    vision_heads: int
    image_size: int
    patch_size: int
    scale_factor: int

    @property
    def image_tokens(self) -> int:
        """Prefix tokens per image: ``(image_size / patch_size)^2 / scale_factor^2``."""
        return (self.image_size // self.patch_size) ** 2 // self.scale_factor**2

    def with_text(self, hidden: int, layers: int) -> VlmSizes:
        """The same VLM with a text model ``hidden`` wide (MLP 2x) and ``layers`` deep."""
        return replace(self, text_hidden=hidden, text_intermediate=2 * hidden, text_layers=layers)


TINY_VLM = VlmSizes(text_hidden=64, text_intermediate=128, text_layers=4, text_heads=4, text_kv_heads=2,
                    text_vocab=None, vision_hidden=32, vision_intermediate=64, vision_layers=2, vision_heads=2,
                    image_size=64, patch_size=16, scale_factor=2)
SMOLVLM2_500M = VlmSizes(text_hidden=960, text_intermediate=2560, text_layers=32, text_heads=15, text_kv_heads=5,
                         text_vocab=49280, vision_hidden=768, vision_intermediate=3072, vision_layers=12,
                         vision_heads=12, image_size=512, patch_size=16, scale_factor=4)
SMOLVLA_VLM_LAYERS = 16
"""``SmolVLAConfig.num_vlm_layers``'s default: the stock policy keeps the first 16 of SmolVLM2's 32 text layers."""
TINY_IMAGE_SIZE = TINY_VLM.image_size
TINY_TEXT_LAYERS = TINY_VLM.text_layers
SPECIAL_TOKENS = (
    "<|pad|>",
    "<|im_start|>",
    "<end_of_utterance>",
    "<fake_token_around_image>",
    "<global-img>",
    "<image>",
    "<unk>",
)
DEFAULT_CORPUS = (
    "pick up the cup and place it on the coaster",
    "put the snack in the tray",
    "wipe the stain off the table",
    "fold the shirt",
    "sort the produce into the bins",
)


def build_tiny_vlm(folder: str | Path, corpus: Iterable[str] = DEFAULT_CORPUS, vocab_size: int = 512,
                   sizes: VlmSizes = TINY_VLM) -> Path:
    """Write a random SmolVLM config + byte-level BPE tokenizer + processor into ``folder``.

    Args:
        folder: where to write (``config.json``, tokenizer and processor files).
        corpus: text the tokenizer is trained on (the task instructions).
        vocab_size: BPE vocabulary size.
        sizes: the VLM's sizes (pass the same to :func:`tiny_smolvla_config`).

    Returns:
        ``folder``, usable as ``SmolVLAConfig.vlm_model_name``.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import LlamaConfig, PreTrainedTokenizerFast
    from transformers.models.smolvlm import (
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bpe = Tokenizer(models.BPE(unk_token="<unk>"))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    bpe.train_from_iterator(list(corpus), trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe,
        pad_token="<|pad|>",
        bos_token="<|im_start|>",
        eos_token="<end_of_utterance>",
        unk_token="<unk>",
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "global_image_token": "<global-img>",
            "image_token": "<image>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    text = LlamaConfig(
        vocab_size=max(len(tok), sizes.text_vocab or 0),
        hidden_size=sizes.text_hidden,
        intermediate_size=sizes.text_intermediate,
        num_hidden_layers=sizes.text_layers,
        num_attention_heads=sizes.text_heads,
        num_key_value_heads=sizes.text_kv_heads,
        head_dim=sizes.text_hidden // sizes.text_heads,
        pad_token_id=tok.pad_token_id,
    )
    vision = SmolVLMVisionConfig(
        hidden_size=sizes.vision_hidden, intermediate_size=sizes.vision_intermediate,
        num_hidden_layers=sizes.vision_layers, num_attention_heads=sizes.vision_heads,
        image_size=sizes.image_size, patch_size=sizes.patch_size,
    )
    SmolVLMConfig(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        scale_factor=sizes.scale_factor,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
    ).save_pretrained(folder)
    size = {"longest_edge": sizes.image_size}
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=size, max_image_size=size),
        tokenizer=tok,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=sizes.image_tokens,
    ).save_pretrained(folder)
    return folder


def tiny_policy_fields(image_keys: Sequence[str], image_size: int, state_dim: int, action_dim: int,
                       chunk_size: int, device: str) -> dict[str, Any]:
    """The config fields a tiny SmolVLA and a tiny pi0.5 share: square RGB cameras, the state, the action
    (padded to LeRobot's 32), one chunk executed whole, never pushed to the Hub.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature

    image = (3, image_size, image_size)
    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=image) for k in image_keys}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return {"chunk_size": chunk_size, "n_action_steps": chunk_size, "max_state_dim": max(32, state_dim),
            "max_action_dim": max(32, action_dim), "input_features": inputs,
            "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
            "device": device, "push_to_hub": False}


def tiny_smolvla_config(
    vlm_dir: str | Path,
    image_keys: Sequence[str],
    state_dim: int = 20,
    action_dim: int = 20,
    chunk_size: int = 10,
    num_steps: int = 4,
    device: str = "cpu",
    text_layers: int = TINY_TEXT_LAYERS,
    image_size: int = TINY_IMAGE_SIZE,
    train_vlm: bool = True,
    train_vision_encoder: bool = True,
):
    """A ``SmolVLAConfig`` for the VLM in ``vlm_dir`` with the given cameras and 20-D state/action.

    Args:
        vlm_dir: a folder from :func:`build_tiny_vlm`.
        image_keys: LeRobot image feature keys (``observation.images.<role>``).
        state_dim: proprio state width.
        action_dim: action width.
        chunk_size: action chunk length (also ``n_action_steps``).
        num_steps: flow-matching denoising steps at inference.
        device: torch device string.
        text_layers: text layers SmolVLA keeps (``num_vlm_layers``): the tiny VLM's depth, or
            :data:`SMOLVLA_VLM_LAYERS` for :data:`SMOLVLM2_500M`.
        image_size: the VLM's image side (``VlmSizes.image_size``).
        train_vlm: train the VLM's text layers, embeddings and connector (the paper trains every VLA
            parameter; SmolVLA's own default, ``train_expert_only=True``, freezes them):
            :func:`umibridge.policy.adapters.set_trained_parts`.
        train_vision_encoder: train the vision tower too.
    """
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    from umibridge.policy.adapters import set_trained_parts

    config = SmolVLAConfig(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        num_vlm_layers=text_layers,  # it truncates text layers[:n]; the default 16 would keep all 4 tiny ones silently
        num_expert_layers=-1,
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
        resize_imgs_with_padding=(image_size, image_size),
        num_steps=num_steps,
        **tiny_policy_fields(image_keys, image_size, state_dim, action_dim, chunk_size, device),
    )
    set_trained_parts(config, train_vlm=train_vlm, train_vision_encoder=train_vision_encoder)
    return config
