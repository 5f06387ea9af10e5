"""Tiny randomly initialised GenPC models built from configs (no download): an SDXL +
depth-ControlNet pipeline (widths as in diffusers' own fast tests) with an in-memory CLIP
tokenizer, and a Shap-E image-to-3D pipeline. Real pipelines, real tensors."""

from __future__ import annotations

import string


def tokenizer():
    """A CLIP BPE tokenizer with a letters-only vocabulary written in memory."""
    from transformers import CLIPTokenizer

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase + string.digits + ",.'":
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    return CLIPTokenizer(vocab=vocab, merges=[], model_max_length=77)


def sdxl_controlnet(seed: int = 0):
    import torch
    from diffusers import (AutoencoderKL, ControlNetModel, EulerDiscreteScheduler,
                           StableDiffusionXLControlNetPipeline, UNet2DConditionModel)
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTextModelWithProjection

    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        block_out_channels=(32, 64), layers_per_block=1, sample_size=16, in_channels=4, out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"), up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        attention_head_dim=(2, 4), use_linear_projection=True, addition_embed_type="text_time",
        addition_time_embed_dim=8, transformer_layers_per_block=(1, 1),
        projection_class_embeddings_input_dim=80,  # 6 time ids × 8 + the pooled text embedding's 32
        cross_attention_dim=64)
    controlnet = ControlNetModel.from_unet(unet, conditioning_embedding_out_channels=(16, 32))
    vae = AutoencoderKL(block_out_channels=[32, 64], in_channels=3, out_channels=3, latent_channels=4,
                        down_block_types=["DownEncoderBlock2D"] * 2, up_block_types=["UpDecoderBlock2D"] * 2)
    text = CLIPTextConfig(bos_token_id=0, eos_token_id=1, pad_token_id=1, hidden_size=32, intermediate_size=37,
                          num_attention_heads=4, num_hidden_layers=2, vocab_size=128, projection_dim=32,
                          hidden_act="gelu")
    scheduler = EulerDiscreteScheduler(beta_start=0.00085, beta_end=0.012, steps_offset=1,
                                       beta_schedule="scaled_linear", timestep_spacing="leading")
    return StableDiffusionXLControlNetPipeline(
        vae=vae, text_encoder=CLIPTextModel(text), text_encoder_2=CLIPTextModelWithProjection(text),
        tokenizer=tokenizer(), tokenizer_2=tokenizer(), unet=unet, controlnet=controlnet, scheduler=scheduler)


def shap_e(seed: int = 0):
    """Shap-E img2img with a renderer whose signed distance crosses zero inside its volume:
    the output layer's sdf bias is set so that half the lattice is inside (a random MLP's
    field is otherwise all one sign, and there is no surface to mesh)."""
    import torch
    from diffusers import HeunDiscreteScheduler, PriorTransformer, ShapEImg2ImgPipeline
    from diffusers.pipelines.shap_e import ShapERenderer
    from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModel

    torch.manual_seed(seed)
    encoder = CLIPVisionModel(CLIPVisionConfig(hidden_size=32, image_size=32, projection_dim=32, intermediate_size=37,
                                               num_attention_heads=4, num_channels=3, num_hidden_layers=2,
                                               patch_size=4))
    processor = CLIPImageProcessor(crop_size=32, do_center_crop=True, do_normalize=True, do_resize=True, size=32,
                                   image_mean=[0.48145466, 0.4578275, 0.40821073],
                                   image_std=[0.26862954, 0.26130258, 0.27577711], resample=3)
    prior = PriorTransformer(num_attention_heads=2, attention_head_dim=16, embedding_dim=32, num_embeddings=32,
                             embedding_proj_dim=32, time_embed_dim=128, num_layers=1, clip_embed_dim=64,
                             additional_embeddings=0, time_embed_act_fn="gelu", norm_in_type="layer",
                             embedding_proj_norm_type="layer", encoder_hid_proj_type=None, added_emb_type=None)
    renderer = ShapERenderer(param_shapes=((8, 93), (8, 8), (8, 8), (8, 8)), d_latent=32, d_hidden=8,
                             n_output=12, background=(0.1, 0.1, 0.1))
    scheduler = HeunDiscreteScheduler(beta_schedule="exp", num_train_timesteps=1024, prediction_type="sample",
                                      use_karras_sigmas=True, clip_sample=True, clip_sample_range=1.0)
    pipe = ShapEImg2ImgPipeline(prior=prior, image_encoder=encoder, image_processor=processor,
                                shap_e_renderer=renderer, scheduler=scheduler)
    _centre_sdf(renderer)
    return pipe


def _centre_sdf(renderer) -> None:
    import torch
    from diffusers.pipelines.shap_e.renderer import volume_query_points

    with torch.no_grad():
        latent = torch.randn(1, 32, 32, generator=torch.Generator().manual_seed(1))
        params = renderer.params_proj(latent)
        for name, param in renderer.mlp.state_dict().items():
            if f"nerstf.{name}" in params:
                param.copy_(params[f"nerstf.{name}"].squeeze(0))
        q = volume_query_points(renderer.volume, 16)[None]
        sdf = renderer.mlp(position=q, direction=None, ts=None, nerf_level="fine", rendering_mode="stf").signed_distance
        renderer.mlp.mlp[-1].bias[0] -= torch.atanh(sdf.median().clamp(-0.99, 0.99))


# the stages at test size (a few seconds a vehicle on a CPU)
TINY = {"device": "cpu", "view": {"views": 32, "hpr_points": 800, "resolution": 64},
        "image": {"steps": 2, "resolution": 64, "prompt": "a photo of a car", "negative_prompt": "blurry"},
        "shape": {"steps": 2, "grid": 24, "points": 4000},
        "fusion": {"scales": [0.9, 1.3, 3], "axis_scales": [0.9, 1.1, 2], "icp_starts": 12}}


def saved(folder, image_pipe=None, shape_pipe=None) -> dict:
    """Save tiny models as their Hub repositories are laid out (``save_pretrained``) under
    ``folder``; the ``complete.genpc`` settings that load them from there."""
    from pathlib import Path

    folder = Path(folder)
    image_pipe = image_pipe or sdxl_controlnet()
    shape_pipe = shape_pipe or shap_e()
    image_pipe.save_pretrained(folder / "sdxl")
    image_pipe.controlnet.save_pretrained(folder / "controlnet")
    image_pipe.vae.save_pretrained(folder / "vae")
    shape_pipe.save_pretrained(folder / "shap-e")
    return {**TINY, "image": {**TINY["image"], "model": str(folder / "sdxl"),
                              "controlnet": str(folder / "controlnet"), "vae": str(folder / "vae")},
            "shape": {**TINY["shape"], "model": str(folder / "shap-e")}}
