"""DreamSim's ensemble in PyTorch from Hugging Face transformers' own ViT (DINO) and CLIP vision
towers: independent implementations of the three backbones, with random weights.

* ``backbone(cfg, seed)`` builds ``ViTModel`` (DINO: exact GELU, eps 1e-6) or
  ``CLIPVisionModelWithProjection`` (CLIP: QuickGELU / OpenCLIP: GELU, eps 1e-5) of ``cfg``'s size.
* ``dreamsim_layout(cfg, model)`` writes its weights with the key names of dreamsim's files
  (DINO's timm layout; CLIP's towers as dreamsim's ``load_clip_as_dino`` expects them: ``ln_pre`` as
  ``pos_drop``, the projection as ``proj`` [D, P], a zero patch-embedding bias).
* ``Reference`` scores as ``dreamsim.PerceptualModel`` with ``normalize_embeds=True``: per-backbone
  mean/std, DINO's CLS from the last block's output (before the final LayerNorm; transformers'
  last ``hidden_states``), CLIP's ``image_embeds``, concatenation, centring and L2 norm, ``1 - cos``;
  LoRA is applied *unmerged* as peft does at inference, ``base(x) + scaling * B(A(x))`` on the
  fused qkv (split into transformers' query / key / value rows).
"""

from __future__ import annotations

import json

import torch
import torch.nn.functional as F
from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection, ViTConfig, ViTModel


def backbone(cfg, seed: int | None = 0):
    """A transformers model of ``cfg``'s structure; random weights (``seed``) unless ``seed`` is None
    (e.g. on the meta device)."""
    common = dict(hidden_size=cfg.width, num_hidden_layers=cfg.depth, num_attention_heads=cfg.heads,
                  intermediate_size=cfg.mlp_dim, image_size=cfg.image, patch_size=cfg.patch,
                  layer_norm_eps=cfg.ln_eps, attn_implementation="eager")
    if cfg.readout == "block_cls":
        model = ViTModel(ViTConfig(**common, hidden_act="gelu", qkv_bias=True, hidden_dropout_prob=0.0,
                                   attention_probs_dropout_prob=0.0), add_pooling_layer=False)
    else:
        model = CLIPVisionModelWithProjection(CLIPVisionConfig(**common, hidden_act=cfg.act,
                                                               projection_dim=cfg.proj_dim))
    if seed is not None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, p in model.named_parameters():
                is_ln_scale = p.ndim == 1 and ("norm" in name or "layrnorm" in name) and name.endswith("weight")
                noise = torch.randn(p.shape, generator=g)
                p.copy_(1 + 0.1 * noise if is_ln_scale else 0.1 * noise)
    return model.eval()


def _hf_blocks(cfg):
    """Per block: (norm1, q, k, v, attn out, norm2, fc1, fc2) prefixes of a transformers state dict."""
    for i in range(cfg.depth):
        if cfg.readout == "block_cls":
            p = f"layers.{i}."  # transformers 5's ViT names
            yield (p + "layernorm_before", p + "attention.q_proj", p + "attention.k_proj", p + "attention.v_proj",
                   p + "attention.o_proj", p + "layernorm_after", p + "mlp.fc1", p + "mlp.fc2")
        else:
            p = f"vision_model.encoder.layers.{i}."
            yield (p + "layer_norm1", p + "self_attn.q_proj", p + "self_attn.k_proj", p + "self_attn.v_proj",
                   p + "self_attn.out_proj", p + "layer_norm2", p + "mlp.fc1", p + "mlp.fc2")


def dreamsim_layout(cfg, model) -> dict[str, torch.Tensor]:
    """``model``'s weights under dreamsim's file keys (see the module docstring)."""
    sd = model.state_dict()
    out = {}
    dino = cfg.readout == "block_cls"
    if dino:
        out["cls_token"] = sd["embeddings.cls_token"]
        out["pos_embed"] = sd["embeddings.position_embeddings"]
        out["patch_embed.proj.weight"] = sd["embeddings.patch_embeddings.projection.weight"]
        out["patch_embed.proj.bias"] = sd["embeddings.patch_embeddings.projection.bias"]
        norm = "layernorm"
    else:
        e = "vision_model.embeddings."
        out["cls_token"] = sd[e + "class_embedding"].reshape(1, 1, -1)
        out["pos_embed"] = sd[e + "position_embedding.weight"][None]
        out["patch_embed.proj.weight"] = sd[e + "patch_embedding.weight"]
        out["patch_embed.proj.bias"] = torch.zeros(cfg.width, device=out["cls_token"].device)
        out["pos_drop.weight"], out["pos_drop.bias"] = sd["vision_model.pre_layrnorm.weight"], \
            sd["vision_model.pre_layrnorm.bias"]
        norm = "vision_model.post_layernorm"
        out["proj"] = sd["visual_projection.weight"].T.contiguous()
    for i, (n1, q, k, v, o, n2, f1, f2) in enumerate(_hf_blocks(cfg)):
        b = f"blocks.{i}."
        for leaf in ("weight", "bias"):
            out[b + f"attn.qkv.{leaf}"] = torch.cat([sd[f"{x}.{leaf}"] for x in (q, k, v)])
            for dst, src in (("norm1", n1), ("attn.proj", o), ("norm2", n2), ("mlp.fc1", f1), ("mlp.fc2", f2)):
                out[b + f"{dst}.{leaf}"] = sd[f"{src}.{leaf}"]
    out["norm.weight"], out["norm.bias"] = sd[f"{norm}.weight"], sd[f"{norm}.bias"]
    return out


def random_lora(configs, r: int, seed: int = 1) -> dict[str, torch.Tensor]:
    """A peft-format adapter for every block's qkv of every backbone (non-zero A and B)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, cfg in enumerate(configs):
        for i in range(cfg.depth):
            key = f"base_model.model.extractor_list.{k}.model.blocks.{i}.attn.qkv"
            out[f"{key}.lora_A.weight"] = 0.2 * torch.randn(r, cfg.width, generator=g)
            out[f"{key}.lora_B.weight"] = 0.2 * torch.randn(3 * cfg.width, r, generator=g)
    return out


def adapter_config(r: int, alpha: float) -> str:
    return json.dumps({"peft_type": "LORA", "r": r, "lora_alpha": alpha, "lora_dropout": 0.3, "bias": "none",
                       "target_modules": ["qkv"], "fan_in_fan_out": False, "task_type": None})


class Reference:
    def __init__(self, configs, models, lora: dict[str, torch.Tensor], scaling: float):
        self.configs, self.models = configs, models
        for k, (cfg, model) in enumerate(zip(configs, models)):
            sd_names = list(_hf_blocks(cfg))
            for i, (_, q, kk, v, *_rest) in enumerate(sd_names):
                a = lora[f"base_model.model.extractor_list.{k}.model.blocks.{i}.attn.qkv.lora_A.weight"]
                b = lora[f"base_model.model.extractor_list.{k}.model.blocks.{i}.attn.qkv.lora_B.weight"]
                for part, name in enumerate((q, kk, v)):
                    rows = b[part * cfg.width:(part + 1) * cfg.width]
                    model.get_submodule(name).register_forward_hook(
                        lambda mod, inp, out, a=a, rows=rows: out + scaling * (inp[0] @ a.T @ rows.T))

    def embed(self, x: torch.Tensor) -> torch.Tensor:  # x [B, 3, S, S] in [0, 1]
        feats = []
        for cfg, model in zip(self.configs, self.models):
            xn = (x - torch.tensor(cfg.mean)[:, None, None]) / torch.tensor(cfg.std)[:, None, None]
            if cfg.readout == "block_cls":
                feats.append(model(pixel_values=xn, output_hidden_states=True).hidden_states[-1][:, 0])
            else:
                feats.append(model(pixel_values=xn).image_embeds)
        e = torch.cat(feats, dim=-1)
        e = e - e.mean(dim=1, keepdim=True)
        return e / e.norm(dim=1, keepdim=True)

    @torch.no_grad()
    def distance(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return 1 - F.cosine_similarity(self.embed(a), self.embed(b), dim=-1)
