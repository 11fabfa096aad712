"""A tiny, offline SmolVLA: a locally built SmolVLM folder and a matching ``SmolVLAConfig``.

SmolVLA builds its VLM from ``vlm_model_name`` with ``AutoConfig`` + ``AutoProcessor`` and, unless
``load_vlm_weights`` is set, random weights. Pointing ``vlm_model_name`` at a folder written here
gives a real SmolVLA (~0.44 M parameters, 4 image tokens per 64x64 view) with no hub access: the
tests and the demo train, save and reload the stock LeRobot class on it.

Sizes: text Llama hidden 64 / 4 layers / 4 heads / 2 KV heads; vision SigLIP hidden 32 / 2
layers, 64x64 images, patch 16, pixel-shuffle scale 2 -> (64/16)^2 / 2^2 = 4 tokens per image.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from umibridge.lerobot_compat import ensure_num2words

TINY_IMAGE_SIZE = 64
TINY_TEXT_HIDDEN = 64
TINY_TEXT_LAYERS = 4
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
                   text_hidden: int = TINY_TEXT_HIDDEN, text_layers: int = TINY_TEXT_LAYERS) -> Path:
    """Write a tiny random SmolVLM config + byte-level BPE tokenizer + processor into ``folder``.

    Args:
        folder: where to write (``config.json``, tokenizer and processor files).
        corpus: text the tokenizer is trained on (the task instructions).
        vocab_size: BPE vocabulary size.
        text_hidden: width of the Llama text model (4 query heads of width text_hidden / 4).
        text_layers: its depth (pass the same to :func:`tiny_smolvla_config`).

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

    ensure_num2words()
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
        vocab_size=len(tok),
        hidden_size=text_hidden,
        intermediate_size=2 * text_hidden,
        num_hidden_layers=text_layers,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=text_hidden // 4,
        pad_token_id=tok.pad_token_id,
    )
    vision = SmolVLMVisionConfig(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
        image_size=TINY_IMAGE_SIZE, patch_size=16,
    )
    SmolVLMConfig(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        scale_factor=2,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
    ).save_pretrained(folder)
    size = {"longest_edge": TINY_IMAGE_SIZE}
    SmolVLMProcessor(
        image_processor=SmolVLMImageProcessor(size=size, max_image_size=size),
        tokenizer=tok,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=4,
    ).save_pretrained(folder)
    return folder


def tiny_smolvla_config(
    vlm_dir: str | Path,
    image_keys: Sequence[str],
    state_dim: int = 20,
    action_dim: int = 20,
    chunk_size: int = 10,
    num_steps: int = 4,
    device: str = "cpu",
    text_layers: int = TINY_TEXT_LAYERS,
):
    """A ``SmolVLAConfig`` for the tiny VLM in ``vlm_dir`` with the given cameras and 20-D state/action.

    Args:
        vlm_dir: a folder from :func:`build_tiny_vlm`.
        image_keys: LeRobot image feature keys (``observation.images.<role>``).
        state_dim: proprio state width.
        action_dim: action width.
        chunk_size: action chunk length (also ``n_action_steps``).
        num_steps: flow-matching denoising steps at inference.
        device: torch device string.
        text_layers: the VLM's text depth, as given to :func:`build_tiny_vlm`.
    """
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    ensure_num2words()
    image = (3, TINY_IMAGE_SIZE, TINY_IMAGE_SIZE)
    inputs = {k: PolicyFeature(type=FeatureType.VISUAL, shape=image) for k in image_keys}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(state_dim,))
    return SmolVLAConfig(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,
        num_vlm_layers=text_layers,  # it truncates text layers[:n]; the default 16 keeps all 4 silently
        num_expert_layers=-1,
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
        resize_imgs_with_padding=(TINY_IMAGE_SIZE, TINY_IMAGE_SIZE),
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        num_steps=num_steps,
        max_state_dim=max(32, state_dim),
        max_action_dim=max(32, action_dim),
        input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
        device=device,
        push_to_hub=False,
    )
