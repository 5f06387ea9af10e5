"""A tiny randomly initialised SAM 3 (transformers) built from configs, fully offline.

Checks pre-processing, tiling, post-processing and lifting — not the weights. Widths are
tiny; the ViT input is 224 px (patch 14 → 16×16 grid, window 8 divides it); the text
encoder allows the 32 tokens the processor pads to; the tokenizer is a CLIP BPE made in
memory from the byte alphabet plus merges for a few words.
"""

from __future__ import annotations

import torch
from tokenizers import pre_tokenizers
from transformers import CLIPTokenizer, Sam3Config, Sam3ImageProcessor, Sam3Model, Sam3Processor
from transformers.models.sam3.configuration_sam3 import (
    Sam3DETRDecoderConfig,
    Sam3DETREncoderConfig,
    Sam3GeometryEncoderConfig,
    Sam3MaskDecoderConfig,
    Sam3VisionConfig,
    Sam3ViTConfig,
)

IMAGE_SIZE, PATCH, WINDOW, HIDDEN, TEXT_LEN = 224, 14, 8, 32, 32


def tiny_tokenizer(words=("car", "person")) -> CLIPTokenizer:
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for ch in pre_tokenizers.ByteLevel.alphabet():
        vocab.setdefault(ch, len(vocab))
        vocab.setdefault(ch + "</w>", len(vocab))
    merges = []
    for w in words:
        cur = w[0]
        for i, ch in enumerate(w[1:], start=1):
            nxt = ch + "</w>" if i == len(w) - 1 else ch
            merges.append((cur, nxt))
            cur += nxt
            vocab.setdefault(cur, len(vocab))
    return CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=TEXT_LEN)


def tiny_sam3(seed: int = 0) -> tuple[Sam3Model, Sam3Processor]:
    torch.manual_seed(seed)
    tok = tiny_tokenizer()
    small = dict(hidden_size=HIDDEN, num_attention_heads=4, intermediate_size=64)
    config = Sam3Config(
        vision_config=Sam3VisionConfig(
            backbone_config=Sam3ViTConfig(
                hidden_size=HIDDEN, intermediate_size=64, num_hidden_layers=2,
                num_attention_heads=4, image_size=IMAGE_SIZE, patch_size=PATCH,
                window_size=WINDOW, global_attn_indexes=[1], pretrain_image_size=IMAGE_SIZE,
            ),
            fpn_hidden_size=HIDDEN, scale_factors=[4.0, 2.0, 1.0, 0.5],
        ),
        text_config=dict(
            vocab_size=len(tok), hidden_size=HIDDEN, intermediate_size=64, projection_dim=HIDDEN,
            num_hidden_layers=1, num_attention_heads=4, max_position_embeddings=TEXT_LEN,
            hidden_act="gelu", bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
            pad_token_id=tok.pad_token_id,
        ),
        geometry_encoder_config=Sam3GeometryEncoderConfig(num_layers=1, **small),
        detr_encoder_config=Sam3DETREncoderConfig(num_layers=1, **small),
        detr_decoder_config=Sam3DETRDecoderConfig(num_layers=1, num_queries=10, **small),
        mask_decoder_config=Sam3MaskDecoderConfig(hidden_size=HIDDEN, num_upsampling_stages=2,
                                                  num_attention_heads=4),
    )
    processor = Sam3Processor(
        image_processor=Sam3ImageProcessor(size={"height": IMAGE_SIZE, "width": IMAGE_SIZE},
                                           mask_size={"height": 56, "width": 56}),
        tokenizer=tok,
    )
    return Sam3Model(config).eval(), processor
