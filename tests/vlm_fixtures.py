"""Tiny random-weight vision-language models built from configs and saved locally (no hub access).

Two architectures, so the VLM path is shown to be generic: LLaVA (a CLIP tower, an MLP
projector, a Llama LM) and Idefics3 (its SigLIP-style tower, a pixel-shuffle connector, a
Llama LM). Each directory holds the model, a word-level tokenizer with an `<image>` token and
the model's own image processor, as `save_pretrained` writes them.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import LlamaConfig, PreTrainedTokenizerFast

from recoverfly.policy.tokenizer import BOS, EOS, PAD, UNK
from recoverfly.sim.prompt import DIRECTION_PHRASES

IMAGE_SIZE = 32
WORDS = (["fly", "and", "find", "the", "target", "is", "a", "action", ":", ".", "-"] + list(DIRECTION_PHRASES)
         + [f"w{i}" for i in range(400)])  # 400 filler words: a base vocabulary whose tail reuse_tail can take


def _tokenizer() -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.WordLevel(unk_token=UNK))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.train_from_iterator(WORDS, trainers.WordLevelTrainer(vocab_size=1000, special_tokens=[PAD, BOS, EOS, UNK]))
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token=PAD, bos_token=BOS, eos_token=EOS, unk_token=UNK)
    fast.add_special_tokens({"additional_special_tokens": ["<image>"]})
    return fast


def _text_config(tok) -> LlamaConfig:
    return LlamaConfig(vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                       num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=256,
                       pad_token_id=tok.pad_token_id, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id)


def _llava(tok):
    from transformers import CLIPImageProcessor, CLIPVisionConfig, LlavaConfig, LlavaForConditionalGeneration

    vision = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                              image_size=IMAGE_SIZE, patch_size=16, projection_dim=32)
    config = LlavaConfig(vision_config=vision, text_config=_text_config(tok), projector_hidden_act="gelu",
                         image_token_index=tok.convert_tokens_to_ids("<image>"), vision_feature_layer=-1)
    processor = CLIPImageProcessor(size={"shortest_edge": IMAGE_SIZE}, crop_size={"height": IMAGE_SIZE, "width": IMAGE_SIZE})
    return LlavaForConditionalGeneration(config), processor


def _idefics3(tok):
    from transformers import Idefics3Config, Idefics3ForConditionalGeneration, Idefics3ImageProcessor
    from transformers.models.idefics3 import Idefics3VisionConfig

    vision = Idefics3VisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                                  image_size=IMAGE_SIZE, patch_size=8)
    config = Idefics3Config(vision_config=vision, text_config=_text_config(tok), scale_factor=2,
                            image_token_id=tok.convert_tokens_to_ids("<image>"))
    processor = Idefics3ImageProcessor(do_image_splitting=False, size={"longest_edge": IMAGE_SIZE},
                                       max_image_size={"longest_edge": IMAGE_SIZE})
    return Idefics3ForConditionalGeneration(config), processor


BUILDERS = {"llava": _llava, "idefics3": _idefics3}


def make_tiny_vlms(root: Path) -> dict[str, Path]:
    """{architecture: directory} of freshly built, saved tiny VLMs (seeded: the same every session)."""
    out = {}
    for name, build in BUILDERS.items():
        torch.manual_seed(0)
        tok = _tokenizer()
        model, processor = build(tok)
        d = Path(root) / name
        model.save_pretrained(d)
        tok.save_pretrained(d)
        processor.save_pretrained(d)
        out[name] = d
    return out


def make_tiny_gpt2(root: Path) -> Path:
    """A tiny GPT-2 (Conv1D layers named c_attn / c_proj / c_fc: not the Llama names)."""
    from transformers import GPT2Config, GPT2LMHeadModel

    torch.manual_seed(0)
    tok = _tokenizer()
    model = GPT2LMHeadModel(GPT2Config(vocab_size=len(tok), n_embd=32, n_layer=1, n_head=2, n_positions=256))
    d = Path(root) / "gpt2"
    model.save_pretrained(d)
    tok.save_pretrained(d)
    return d
