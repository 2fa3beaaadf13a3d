"""The PyTorch peer of the worldtokens engine: the same World Tokens policy, read from the same
package, in PyTorch (docs/REFERENCE.md is the computation; benches/peer/README.md the how-to).

* Qwen3-VL: transformers' `Qwen3VLForConditionalGeneration`, loaded from the package folder
  (`config.json`, `model.safetensors`), SDPA attention. Only its inner `Qwen3VLModel` runs (the
  policy never computes logits; neither does the engine).
* World Adapter and DiT head: the classes of `tests/fixtures/reference_policy.py` (imported, not
  copied), loaded from `policy.safetensors` (`world_adapter.*`, `action_model.*`). Their forward
  passes run here around the reference modules' own weights, with the conditioning cached as the
  paper (and the engine, REFERENCE §9.3) does, SDPA for attention; `check_against_reference` holds
  this to the reference classes' own forward.
* Prompt (§4.1), preprocessing (§3; the fast Qwen2-VL image processor of the installed transformers
  and the policy's optional Pillow-bicubic `image_size` resize), un-normalization (§10).

Works with transformers 4.57 (the pinned reference) and 5.x; the differences are handled in
`_vlm_kwargs`, `_image_processor_class`, `VlmFeatures` and `hidden_state_semantics`.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import pathlib
import platform
import re
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
import transformers
from PIL import Image
from safetensors import safe_open
from safetensors.torch import load_file

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "fixtures"))
import reference_policy as ref  # noqa: E402  (WorldAdapter, ActionExpert: the project's reference)

TRANSFORMERS = tuple(int(p) for p in re.findall(r"\d+", transformers.__version__)[:2])
DTYPES = {"f32": torch.float32, "bf16": torch.bfloat16, "f16": torch.float16}
ASSETS = ROOT / "models" / "assets"
SAMPLE_VIEWS = [ASSETS / "primary_224x224.png", ASSETS / "wrist_300x200.png"]


def sample_instruction() -> str:
    """The engine's `SAMPLE_INSTRUCTION` (models/src/tools/presets.rs), read from the source."""
    src = (ROOT / "models" / "src" / "tools" / "presets.rs").read_text()
    m = re.search(r'pub const SAMPLE_INSTRUCTION: &str = "([^"]*)";', src)
    if not m:
        raise RuntimeError("SAMPLE_INSTRUCTION not found in models/src/tools/presets.rs")
    return m.group(1)


def policy_shapes():
    """POLICY_GEMM_SHAPES and POLICY_ATTENTION of models/src/tools/shapes.rs, read from the source."""
    src = (ROOT / "models" / "src" / "tools" / "shapes.rs").read_text()

    def block(name):
        m = re.search(rf"pub const {name}: &\[[^\]]*\] = &\[(.*?)\n\];", src, re.S)
        if not m:
            raise RuntimeError(f"{name} not found in models/src/tools/shapes.rs")
        return m.group(1)

    gemm = [(lbl, int(m), int(k), int(n))
            for lbl, m, k, n in re.findall(r'\("([^"]+)",\s*(\d+),\s*(\d+),\s*(\d+)\)', block("POLICY_GEMM_SHAPES"))]
    attn = []
    pat = r'\("([^"]+)",\s*(\d+),\s*(\d+),\s*(\d+),\s*(\d+),\s*(\d+),\s*(true|false),\s*(None|Some\((\d+)\))\)'
    for lbl, sq, skv, h, hkv, hd, causal, _, seg in re.findall(pat, block("POLICY_ATTENTION")):
        attn.append(dict(label=lbl, sq=int(sq), skv=int(skv), heads=int(h), kv_heads=int(hkv), head_dim=int(hd),
                         causal=causal == "true", segment=int(seg) if seg else None))
    if not gemm or not attn:
        raise RuntimeError("could not parse models/src/tools/shapes.rs")
    return gemm, attn


# ---------------------------------------------------------------------------------------------
# Devices and timing


def cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_device(device: torch.device) -> dict:
    """The fields `worldtokens bench --json` takes from wgpu, filled in for a torch device."""
    versions = f"torch {torch.__version__}, transformers {transformers.__version__}"
    if device.type == "cuda":
        p = torch.cuda.get_device_properties(device)
        return dict(adapter=p.name, backend=f"PyTorch CUDA {torch.version.cuda}", device_type="DiscreteGpu",
                    driver=versions, device=f"{device} ({p.name}, {p.total_memory / 2**30:.0f} GiB, "
                                              f"{p.multi_processor_count} SMs)")
    cores = os.cpu_count()
    return dict(adapter=f"{cpu_name()} ({torch.get_num_threads()} threads)", backend="PyTorch CPU",
                device_type="Cpu", driver=versions,
                device=f"cpu: {cpu_name()}, {torch.get_num_threads()} torch threads of {cores} cores")


class Timer:
    """Stage boundaries: CUDA events on a GPU, synchronized host timers on the CPU (CPU ops run
    synchronously, so perf_counter at each boundary is the stage's time)."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        self.marks = []

    def mark(self, name):
        if self.cuda:
            e = torch.cuda.Event(enable_timing=True)
            e.record()
            self.marks.append((name, e))
        else:
            self.marks.append((name, time.perf_counter()))

    def spans_ms(self) -> dict:
        """{name: ms from the previous mark to this one}; call after the step's results are on the host."""
        out = {}
        for (_, a), (name, b) in zip(self.marks, self.marks[1:]):
            out[name] = a.elapsed_time(b) if self.cuda else (b - a) * 1e3
        return out


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def quantile(sorted_values, q):
    """numpy's default (linear) quantile, as `worldtokens bench` computes it."""
    return float(np.quantile(np.asarray(sorted_values, dtype=np.float64), q)) if sorted_values else float("nan")


# ---------------------------------------------------------------------------------------------
# Package files


class Package:
    def __init__(self, path):
        self.path = pathlib.Path(path)
        if not (self.path / "config.json").exists():
            raise SystemExit(f"{self.path}: not a source package folder (no config.json); the peer reads the "
                             "folder layout of docs/REFERENCE.md §12.1 (e.g. `worldtokens synth --out DIR`)")
        self.config = json.loads((self.path / "config.json").read_text())
        p = self.path / "policy_config.json"
        self.policy = json.loads(p.read_text()) if p.exists() else {}
        self.texts = {f.name: f.read_text() for f in self.path.glob("*.json")}
        self.random_weights = any("random weights (synthetic" in t for t in self.texts.values())

    def tensor_dtype(self, name):
        """The stored dtype of a VLM tensor (single file or shards), or None."""
        st = {"BF16": torch.bfloat16, "F16": torch.float16, "F32": torch.float32}
        for f in sorted(self.path.glob("model*.safetensors")):
            with safe_open(str(f), "pt") as fh:
                if name in fh.keys():
                    return st.get(fh.get_slice(name).get_dtype())
        return None

    def weight_files(self):
        files = sorted(self.path.glob("model*.safetensors")) + [self.path / "policy.safetensors"]
        return [f for f in files if f.exists()]

    # Policy config with REFERENCE §12.2 defaults.
    def adapter_cfg(self):
        a = self.policy.get("world_adapter", {}) or {}
        return dict(num_queries=a.get("num_queries", 256), num_layers=a.get("num_layers", 12),
                    hidden_size=a.get("hidden_size", 2048), num_heads=a.get("num_heads", 8),
                    ffn_size=a.get("ffn_size", 2048), norm_eps=a.get("norm_eps", 1e-5))

    def head_cfg(self):
        h = self.policy.get("action_head", {}) or {}
        d = h.get("hidden_size", 768)
        if h.get("ffn_size", 4 * d) != 4 * d:
            raise SystemExit("action_head.ffn_size must be 4 × hidden_size (REFERENCE §12.2)")
        return dict(d=d, heads=h.get("num_heads", 12), layers=h.get("num_layers", 16),
                    output_dim=h.get("output_dim", 1024), mlp=h.get("mlp_hidden_size", 1024),
                    action_dim=h.get("action_dim", 7), state_dim=h.get("state_dim", 0),
                    horizon=h.get("action_horizon", 8), future=h.get("num_future_tokens", 32),
                    max_seq=h.get("max_seq_len", 1024), interleave=h.get("interleave_self_attention", True),
                    steps=h.get("num_inference_steps", 4))

    @property
    def architecture(self):
        return self.policy.get("architecture", "world_tokens")

    @property
    def vlm_features(self):
        return self.policy.get("vlm_features", "last_prenorm")

    def prompt_for(self, instruction):
        return self.policy.get("prompt", "{instruction}").replace("{instruction}", instruction)

    def statistics(self, action_dim):
        """(mode, low, high, mask) for §10, or None when the package has no statistics file."""
        n = self.policy.get("action_normalization", {}) or {}
        mode = n.get("mode", "min_max")
        path = self.path / n.get("stats", "dataset_statistics.json")
        if not path.exists():
            return None
        data = json.loads(path.read_text())
        if isinstance(data.get("action"), dict):
            entry = data
        else:
            names = [k for k, v in data.items() if isinstance(v, dict) and "action" in v]
            name = n.get("dataset")
            if name is None:
                if len(names) != 1:
                    raise SystemExit(f"{path}: {len(names)} datasets; set action_normalization.dataset")
                name = names[0]
            entry = data[name]
        a = entry["action"]
        lo = a.get("q01", a["min"]) if mode == "q99" else a["min"]
        hi = a.get("q99", a["max"]) if mode == "q99" else a["max"]
        mask = a.get("mask", [True] * action_dim)
        if mode not in ("min_max", "q99"):
            raise SystemExit(f"normalization mode {mode!r} is not min_max or q99")
        return mode, lo, hi, mask


def read_through(files) -> tuple[int, float]:
    """Read the weight files once with 16 MiB reads (the yardstick `worldtokens bench` reports)."""
    t = time.perf_counter()
    total = 0
    for f in files:
        with open(f, "rb", buffering=0) as fh:
            while True:
                b = fh.read(16 << 20)
                if not b:
                    break
                total += len(b)
    return total, (time.perf_counter() - t) * 1e3


# ---------------------------------------------------------------------------------------------
# transformers 4.57 / 5.x differences


def _vlm_kwargs(dtype):
    """from_pretrained keywords: `torch_dtype` became `dtype` in 4.56 and is gone in 5.x."""
    kw = dict(attn_implementation="sdpa")
    if TRANSFORMERS >= (4, 56):
        kw["dtype"] = dtype
    else:
        kw["torch_dtype"] = dtype
    return kw


def _image_processor_class():
    """4.57: `Qwen2VLImageProcessorFast` (the deployed fast processor; the slow class ignores the
    `size` dict, REFERENCE §3.1). 5.x: the torchvision-backed `Qwen2VLImageProcessor` is the fast one
    (and `...Pil` the slow one); `...Fast` is gone."""
    if TRANSFORMERS >= (5, 0):
        return transformers.Qwen2VLImageProcessor
    if hasattr(transformers, "Qwen2VLImageProcessorFast"):
        return transformers.Qwen2VLImageProcessorFast
    raise SystemExit(f"transformers {transformers.__version__} has no fast Qwen2-VL image processor")


# Qwen3-VL's preprocessor_config.json (REFERENCE §3.1), used when the package has none.
DEFAULT_PREPROCESSOR = dict(size={"shortest_edge": 65536, "longest_edge": 16777216}, patch_size=16,
                            temporal_patch_size=2, merge_size=2, image_mean=[0.5, 0.5, 0.5],
                            image_std=[0.5, 0.5, 0.5])


def image_processor(pkg: Package):
    cls = _image_processor_class()
    cfg = dict(DEFAULT_PREPROCESSOR)
    p = pkg.path / "preprocessor_config.json"
    if p.exists():
        user = json.loads(p.read_text())
        for k in ("size", "patch_size", "temporal_patch_size", "merge_size", "image_mean", "image_std",
                  "min_pixels", "max_pixels", "do_rescale", "rescale_factor", "do_normalize", "resample"):
            if k in user:
                cfg[k] = user[k]
    return cls(**cfg)


class VlmFeatures:
    """Qwen3-VL returning the features the policy reads (`vlm_features`, REFERENCE §6.7), the same
    under both transformers versions.

    `output_hidden_states` is where 4.57 and 5.x differ: under 4.57 `hidden_states[-1]` of the
    conditional-generation output is the residual stream *before* the final RMSNorm, under 5.x it is
    normed. The peer therefore does not read that tuple for the last layer: for `last_prenorm` the
    final norm is replaced by the identity, so `last_hidden_state` is the pre-norm stream (the norm's
    output is unused by the policy, and the engine does not compute it either); `last_normed` keeps
    it; `{"layer": N}` runs only decoder layers 0..N (the model cut after N, DeepStack additions
    included for N ≤ 2 exactly as `hidden_states[N+1]` has them) with the identity as the norm.
    `hidden_state_semantics` checks these claims against the installed version."""

    def __init__(self, cg_model, spec):
        self.model = cg_model.model  # Qwen3VLModel: vision tower + language model, no lm_head
        lm = self.model.language_model
        self.spec = spec
        self.final_norm = lm.norm
        if spec == "last_prenorm":
            lm.norm = torch.nn.Identity()
        elif spec == "last_normed":
            pass
        elif isinstance(spec, dict) and "layer" in spec:
            n = int(spec["layer"])
            if not 0 <= n < len(lm.layers):
                raise SystemExit(f"vlm_features layer {n} out of range")
            lm.layers = lm.layers[: n + 1]
            lm.norm = torch.nn.Identity()
        else:
            raise SystemExit(f"unknown vlm_features {spec!r}")
        params = inspect.signature(self.model.forward).parameters
        # 5.x: MRoPE needs the processor's `mm_token_type_ids` (0 text, 1 image, 2 video); 4.57 derives
        # the image positions from input_ids itself and has no such argument.
        self.needs_token_types = "mm_token_type_ids" in params
        self.image_token_id = cg_model.config.image_token_id

    def kwargs(self, input_ids, pixel_values, grid):
        # An explicit all-ones attention mask (the tokenizer's, as starVLA passes it): without a mask
        # *and* without a KV cache, transformers 4.57's `create_causal_mask` reads the text position
        # ids as packed sequences (`find_packed_sequence_indices`) and, since MRoPE positions do not
        # advance by one across the image tokens, splits the prompt into unrelated blocks — wrong
        # features (checked against the project's 4.57 fixture). No KV cache is needed for a prefill.
        kw = dict(input_ids=input_ids, attention_mask=torch.ones_like(input_ids), pixel_values=pixel_values,
                  image_grid_thw=grid, use_cache=False)
        if self.needs_token_types:
            kw["mm_token_type_ids"] = (input_ids == self.image_token_id).to(torch.int32)
        return kw

    def __call__(self, input_ids, pixel_values, grid):
        return self.batch(input_ids, pixel_values, grid)[0]

    def batch(self, input_ids, pixel_values, grid):
        """(B, S, d) for B prompts of one length (input_ids (B, S); the images of all in order)."""
        return self.model(**self.kwargs(input_ids, pixel_values, grid)).last_hidden_state


def hidden_state_semantics(cg_model, vlm: VlmFeatures, input_ids, pixel_values, grid) -> dict:
    """What `output_hidden_states=True` gives under the installed transformers, against the pre-norm
    stream: returns {"hidden_states_last": "prenorm" | "normed" | "other", ...} (4.57: prenorm,
    5.x: normed, REFERENCE §6.7). Only meaningful for `last_prenorm` packages."""
    lm = vlm.model.language_model
    saved = lm.norm
    with torch.inference_mode():
        pre = vlm(input_ids, pixel_values, grid).float()
        lm.norm = vlm.final_norm
        try:
            out = cg_model(**vlm.kwargs(input_ids, pixel_values, grid), output_hidden_states=True,
                           logits_to_keep=1)
        finally:
            lm.norm = saved
        last = out.hidden_states[-1][0].float()
        normed = vlm.final_norm(pre.to(vlm.final_norm.weight.dtype)).float()

    def rel(a, b):
        return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))

    r_pre, r_norm = rel(last, pre), rel(last, normed)
    kind = "prenorm" if r_pre < 1e-5 else "normed" if r_norm < 1e-5 else "other"
    return dict(hidden_states_last=kind, entries=len(out.hidden_states), rel_to_prenorm=r_pre,
                rel_to_normed=r_norm)


# ---------------------------------------------------------------------------------------------
# Views and prompt


def load_view(path_or_image, size=None) -> torch.Tensor:
    """An RGB uint8 (3, H, W) tensor; `size` = (W, H) resizes with Pillow bicubic first (the policy's
    `image_size`, or the benchmark's view size, as the engine does with its Pillow-exact resampler)."""
    im = path_or_image if isinstance(path_or_image, Image.Image) else Image.open(path_or_image)
    im = im.convert("RGB")
    if size is not None and tuple(im.size) != tuple(size):
        im = im.resize(tuple(size), Image.BICUBIC)
    return torch.from_numpy(np.asarray(im).copy()).permute(2, 0, 1).contiguous()


class Prompt:
    """The Instruct chat layout of REFERENCE §4.1, built as the engine builds it (the package's
    `chat_template.json`, if any, is not interpreted by either): one user turn with one image per view
    then the prompt text, the generation prompt, each `<|image_pad|>` repeated once per merged patch,
    tokenized with the package's `tokenizer.json` (special tokens recognized, nothing added)."""

    def __init__(self, pkg: Package):
        from tokenizers import Tokenizer

        self.tok = Tokenizer.from_file(str(pkg.path / "tokenizer.json"))
        pad = self.tok.token_to_id("<|image_pad|>")
        if pad != pkg.config.get("image_token_id"):
            raise SystemExit(f"tokenizer's <|image_pad|> is {pad}, config.json's image_token_id "
                             f"{pkg.config.get('image_token_id')}: the tokenizer belongs to another checkpoint")
        self.pkg = pkg

    def ids(self, instruction, pads_per_view) -> list[int]:
        if "<|image_pad|>" in instruction:
            raise SystemExit("the instruction contains <|image_pad|>")
        views = "".join("<|vision_start|>" + "<|image_pad|>" * n + "<|vision_end|>" for n in pads_per_view)
        text = f"<|im_start|>user\n{views}{self.pkg.prompt_for(instruction)}<|im_end|>\n<|im_start|>assistant\n"
        return self.tok.encode(text, add_special_tokens=False).ids


# ---------------------------------------------------------------------------------------------
# World Adapter and DiT head around the reference modules


def _sdpa_heads(x, heads):
    """(..., n, d) → (..., heads, n, d / heads): a leading batch dimension, or none."""
    *lead, n, d = x.shape
    return x.view(*lead, n, heads, d // heads).transpose(-2, -3)


def _merge_heads(a):
    """(..., heads, n, dh) → (..., n, heads · dh)."""
    a = a.transpose(-2, -3)
    return a.reshape(*a.shape[:-2], a.shape[-2] * a.shape[-1])


def _sdpa(q, k, v, mask=None):
    """SDPA on (heads, n, dh) or (B, heads, n, dh); the unbatched form through SDPA's 4-D one."""
    if q.dim() == 3:
        return F.scaled_dot_product_attention(q[None], k[None], v[None], attn_mask=mask)[0]
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)


def mha_sdpa(m: ref.MHA, x, ctx, key_mask=None):
    """reference_policy.MHA.forward with F.scaled_dot_product_attention (scale 1/√head_dim); x and
    ctx (n, d) or (B, n, d), key_mask (S,) or (B, S)."""
    q = _sdpa_heads(m.q_proj(x), m.heads)
    k = _sdpa_heads(m.k_proj(ctx), m.heads)
    v = _sdpa_heads(m.v_proj(ctx), m.heads)
    mask = None if key_mask is None else key_mask[..., None, None, :]
    return m.o_proj(_merge_heads(_sdpa(q, k, v, mask)))


def adapter_forward(adapter: ref.WorldAdapter, h, key_mask=None):
    """reference_policy.WorldAdapter.forward, with SDPA (REFERENCE §7.2); h (S, d) or (B, S, d)."""
    q = adapter.queries
    if h.dim() == 3:
        q = q.expand(h.shape[0], -1, -1)
    for b in adapter.blocks:
        c = b.norm_context(h)
        q = q + mha_sdpa(b.cross_attn, b.norm_query(q), c, key_mask)
        x = b.norm_self(q)
        q = q + mha_sdpa(b.self_attn, x, x)
        q = q + b.ffn.fc2(F.gelu(b.ffn.fc1(b.norm_ffn(q))))
    return adapter.norm_out(q)


class Head:
    """The DiT action expert's flow loop (REFERENCE §8-§9) around a reference `ActionExpert`, with the
    conditioning cached as REFERENCE §9.3 (and the paper) has it:

    * once, at setup (independent of the observation): per flow step, the timestep embedding of its
      bucket, every block's AdaLN (scale, shift), the output layer's (shift, scale) and the action
      encoder's sinusoid features;
    * once per control step: the state token and every cross-attention block's encoder K/V;
    * per flow step: the action encoder, the 16 blocks (queries and self-attention K/V), the output
      layer, the decoder and the Euler update.

    `cache=False` recomputes all of it inside every flow step (the engine's --no-cache-conditioning).
    The arithmetic is the reference's, op for op, except softmax(q·kᵀ/√d)·v is SDPA."""

    def __init__(self, expert: ref.ActionExpert, steps: int, cache: bool = True):
        self.e = expert
        self.steps = steps
        self.cache = cache
        self.buckets = [int(k / steps * 1000) for k in range(steps)]
        self.d = expert.d
        self.horizon = expert.horizon
        self.heads = expert.model.transformer_blocks[0].attn1.heads
        self.cond = None

    # -- per bucket (observation-independent)
    def _timestep(self, b, dev, dt):
        # reference_policy.TimestepEncoder.forward, on the weights' device.
        half = 128
        exponent = -math.log(10000) * torch.arange(half, dtype=torch.float32, device=dev) / (half - 1)
        e = torch.tensor([float(b)], device=dev)[:, None] * torch.exp(exponent)[None, :]
        tp = torch.cat([torch.cos(e), torch.sin(e)], dim=-1).to(dt)
        t = self.e.model.timestep_encoder.timestep_embedder
        return t.linear_2(F.silu(t.linear_1(tp)))

    def _tau(self, b, dev, dt):
        # The action encoder's sinusoid features (reference ActionExpert.velocity).
        half = self.d // 2
        f = float(b) * torch.exp(-torch.arange(half, dtype=torch.float32, device=dev) * math.log(10000) / half)
        return torch.cat([torch.sin(f), torch.cos(f)])[None, :].to(dt)

    def conditioning(self, k):
        w = self.e.model.proj_out_1.weight
        dev, dt = w.device, w.dtype
        b = self.buckets[k]
        temb = self._timestep(b, dev, dt)
        st = F.silu(temb)
        mods = []
        for blk in self.e.model.transformer_blocks:
            m = blk.norm1.linear(st)
            mods.append((m[:, : self.d], m[:, self.d:]))  # scale, shift
        o = self.e.model.proj_out_1(st)
        return mods, (o[:, : self.d], o[:, self.d:]), self._tau(b, dev, dt)  # (shift, scale)

    def setup(self):
        """The observation-independent conditioning (at 'compile' time, as the engine)."""
        if self.cache:
            self.cond = [self.conditioning(k) for k in range(self.steps)]

    # -- per control step
    def encoder_kv(self, enc):
        kv = []
        for blk in self.e.model.transformer_blocks:
            if blk.cross:
                a = blk.attn1
                kv.append((_sdpa_heads(a.to_k(enc), self.heads), _sdpa_heads(a.to_v(enc), self.heads)))
            else:
                kv.append(None)
        return kv

    def state_token(self, state):
        if state is None:
            return None
        se = self.e.state_encoder
        return se.layer2(F.relu(se.layer1(state[..., None, :])))  # (1, d) or (B, 1, d)

    # -- per flow step
    def velocity(self, x, cond, kv, state_tok):
        """x: (H, A), or (B, H, A) for a batch (then kv and state_tok batched too)."""
        e, d = self.e, self.d
        mods, (oshift, oscale), tau = cond
        ae = e.action_encoder
        lead = x.shape[:-2]
        a = ae.layer3(F.silu(ae.layer2(torch.cat([ae.layer1(x), tau.expand(*x.shape[:-1], -1)], dim=-1))))
        a = a + e.position_embedding.weight[: x.shape[-2]]
        parts = ([] if state_tok is None else [state_tok]) + [e.future_tokens.weight.expand(*lead, -1, -1), a]
        h = torch.cat(parts, dim=-2)
        for blk, (scale, shift), kvi in zip(e.model.transformer_blocks, mods, kv):
            n = F.layer_norm(h, (d,), eps=1e-5) * (1 + scale) + shift
            at = blk.attn1
            q = _sdpa_heads(at.to_q(n), self.heads)
            if kvi is None:
                k, v = _sdpa_heads(at.to_k(n), self.heads), _sdpa_heads(at.to_v(n), self.heads)
            else:
                k, v = kvi
            h = h + at.to_out[0](_merge_heads(_sdpa(q, k, v)))
            hn = F.layer_norm(h, (d,), eps=1e-5)
            h = h + blk.ff.net[2](F.gelu(blk.ff.net[0].proj(hn), approximate="tanh"))
        y = e.model.proj_out_2(F.layer_norm(h, (d,), eps=1e-6) * (1 + oscale) + oshift)
        v = e.action_decoder.layer2(F.relu(e.action_decoder.layer1(y)))
        return v[..., -self.horizon:, :]

    def sample(self, enc, noise, state=None):
        """Per control step: encoder K/V and state token once, then the Euler loop."""
        kv = self.encoder_kv(enc) if self.cache else None
        st = self.state_token(state)
        x = noise
        for k in range(self.steps):
            if self.cache:
                cond, kvk = self.cond[k], kv
            else:
                cond, kvk = self.conditioning(k), self.encoder_kv(enc)
            x = x + (1.0 / self.steps) * self.velocity(x, cond, kvk, st)
        return x


# ---------------------------------------------------------------------------------------------
# The policy


def _strip(tensors, prefix):
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


class PeerPolicy:
    """One package on one torch device in one dtype; `step` is one control step."""

    def __init__(self, pkg_path, device="cpu", dtype="bf16", cache_conditioning=True, image_size="package"):
        self.pkg = Package(pkg_path)
        self.device = torch.device(device)
        self.dtype_name = dtype
        self.dtype = DTYPES[dtype]
        self.cache = cache_conditioning
        self.image_size = self.pkg.policy.get("image_size") if image_size == "package" else image_size
        from transformers import Qwen3VLForConditionalGeneration

        cg = Qwen3VLForConditionalGeneration.from_pretrained(str(self.pkg.path), **_vlm_kwargs(self.dtype))
        # The policy never computes logits: drop the (tied) output head so it costs no memory when
        # the loader did not tie it (4.57 reports it as newly initialized on these packages).
        cg.lm_head = torch.nn.Identity()
        # The vision position table stays in its checkpoint dtype whatever the run's dtype: the
        # reference resamples it with every weight, product and sum rounded to the table's dtype
        # (REFERENCE §5.2), and the engine does the same, so an f32 run keeps a bf16 table in bf16.
        pe = cg.model.visual.pos_embed
        self.pos_embed_dtype = self.pkg.tensor_dtype("model.visual.pos_embed.weight") or pe.weight.dtype
        pe.to(self.pos_embed_dtype)
        cg = cg.to(self.device).eval()
        self.cg = cg
        self.vlm = VlmFeatures(cg, self.pkg.vlm_features)
        self.processor = image_processor(self.pkg)
        self.prompt = Prompt(self.pkg)
        weights = load_file(str(self.pkg.path / "policy.safetensors"))
        d_h = self.pkg.config["text_config"]["hidden_size"]
        has_adapter = any(k.startswith("world_adapter.") for k in weights)
        if (self.pkg.architecture == "world_tokens") != has_adapter:
            raise SystemExit(f"architecture {self.pkg.architecture} but world_adapter.* weights "
                             f"{'present' if has_adapter else 'absent'}")
        self.adapter = None
        enc_width = d_h
        if has_adapter:
            a = self.pkg.adapter_cfg()
            self.adapter = ref.WorldAdapter(a["num_queries"], a["num_layers"], a["hidden_size"], d_h, a["num_heads"],
                                            a["ffn_size"], a["norm_eps"]).eval()
            self.adapter.load_state_dict(_strip(weights, "world_adapter."))
            self.adapter.to(self.device, self.dtype)
            enc_width = a["hidden_size"]
        h = self.pkg.head_cfg()
        self.head_cfg = h
        self.expert = ref.ActionExpert(h["d"], h["heads"], h["layers"], enc_width, h["output_dim"], h["mlp"],
                                       h["action_dim"], h["state_dim"], h["horizon"], h["future"], h["max_seq"],
                                       interleave=h["interleave"]).eval()
        self.expert.load_state_dict(_strip(weights, "action_model."))
        self.expert.to(self.device, self.dtype)
        self.head = Head(self.expert, h["steps"], cache=cache_conditioning)
        stats = self.pkg.statistics(h["action_dim"])
        self.stats = None
        if stats is not None:
            _, lo, hi, mask = stats
            t = lambda v, dt=torch.float32: torch.tensor(v, dtype=dt, device=self.device)  # noqa: E731
            self.stats = (t(lo), t(hi), t(mask, torch.bool))
        self.adapter_fn = adapter_forward
        self.head_fn = self.head.sample
        self.compiled = None

    # -- setup after load
    def setup(self, compile_mode=None):
        """The observation-independent work (cached conditioning) and, with `compile_mode`,
        torch.compile of the vision tower, the language model, the adapter and the head."""
        with torch.inference_mode():
            self.head.setup()
        if compile_mode is not None:
            kw = {} if compile_mode == "default" else {"mode": compile_mode}
            self.vlm.model.visual.compile(**kw)
            self.vlm.model.language_model.compile(**kw)
            self.adapter_fn = torch.compile(adapter_forward, **kw)
            self.head_fn = torch.compile(self.head.sample, **kw)
            self.compiled = compile_mode

    # -- inputs
    def views(self, paths_or_images, size=None):
        """Camera views as uint8 tensors already on the device."""
        size = size if size is not None else self.image_size
        return [load_view(p, size).to(self.device) for p in paths_or_images]

    def default_state(self):
        sd = self.head_cfg["state_dim"]
        return torch.zeros(sd, dtype=self.dtype, device=self.device) if sd > 0 else None

    def noise(self, generator=None):
        h = self.head_cfg
        return torch.randn(h["horizon"], h["action_dim"], generator=generator, device=self.device, dtype=self.dtype)

    def unnormalize(self, x):
        x = x.float()
        if self.stats is None:
            return x
        lo, hi, mask = self.stats
        return torch.where(mask, (x + 1) / 2 * (hi - lo) + lo, x)

    def preprocess(self, views):
        out = self.processor(images=list(views), return_tensors="pt", device=self.device)
        pv = out["pixel_values"].to(self.device)
        grid = out["image_grid_thw"].to(self.device)
        merge = self.processor.merge_size
        pads = [int(t * hh * ww) // (merge * merge) for t, hh, ww in grid.tolist()]
        return pv, grid, pads

    # -- one control step
    def step(self, views, instruction, state=None, noise=None, timer: Timer | None = None, capture=False):
        """views: uint8 (3, H, W) tensors on the device; returns {"actions": (H, A) f32 on the host, …}."""
        t = timer or Timer(self.device)
        with torch.inference_mode():
            t.mark("begin")
            pv, grid, pads = self.preprocess(views)
            ids = torch.tensor([self.prompt.ids(instruction, pads)], dtype=torch.long, device=self.device)
            t.mark("preprocess")
            feats = self.vlm(ids, pv.to(self.dtype), grid)
            t.mark("vlm")
            enc = self.adapter_fn(self.adapter, feats) if self.adapter is not None else feats
            t.mark("adapter")
            if noise is None:
                noise = self.noise()
            x = self.head_fn(enc, noise.to(self.dtype), state)
            actions = self.unnormalize(x)
            t.mark("head")
            out = {"actions": actions.cpu()}
        if capture:
            out.update({
                "vision.pixel_values": pv.float().cpu(), "vlm.input_ids": ids[0].cpu(),
                "vlm.features": feats.float().cpu(), "actions.normalized": x.float().cpu(),
            })
            if self.adapter is not None:
                out["adapter.world_tokens"] = enc.float().cpu()
        return out

    def step_batch(self, views, instruction, noises, state=None, timer: Timer | None = None):
        """B copies of one observation (the engine's `bench --batch`), each row its own noise
        (noises (B, H, A)), as one batched forward: the images of every row through the processor
        and the vision tower together, the B prompts (one length: no padding) through the language
        model as a batch, the adapter and the flow loop with a leading batch dimension. Returns
        the actions (B, H, A) f32 on the host."""
        t = timer or Timer(self.device)
        b = noises.shape[0]
        with torch.inference_mode():
            t.mark("begin")
            pv, grid, pads = self.preprocess(list(views) * b)
            row = self.prompt.ids(instruction, pads[: len(views)])
            ids = torch.tensor([row] * b, dtype=torch.long, device=self.device)
            t.mark("preprocess")
            feats = self.vlm.batch(ids, pv.to(self.dtype), grid)
            t.mark("vlm")
            enc = self.adapter_fn(self.adapter, feats) if self.adapter is not None else feats
            t.mark("adapter")
            states = None if state is None else state.expand(b, -1)
            x = self.head_fn(enc, noises.to(self.dtype), states)
            actions = self.unnormalize(x).cpu()
            t.mark("head")
        return actions


def check_against_reference(policy: PeerPolicy, feats, noise, state=None) -> dict:
    """The peer's adapter and head (SDPA, cached conditioning) against the reference classes' own
    forward (`WorldAdapter.forward`, `ActionExpert.sample`), on CPU copies in f32: max |Δ| / max |ref|."""
    import copy

    out = {}
    with torch.inference_mode():
        feats = feats.float().cpu()
        enc = feats
        if policy.adapter is not None:
            ad = copy.deepcopy(policy.adapter).float().cpu()
            w_ref = ad(feats)
            w = adapter_forward(ad, feats)
            out["adapter"] = float((w - w_ref).abs().max() / w_ref.abs().max())
            enc = w_ref
        ex = copy.deepcopy(policy.expert).float().cpu()
        st = None if state is None else state.float().cpu()
        x_ref, _ = ex.sample(enc, noise.float().cpu(), policy.head.steps, st)
        for cache in (True, False):
            hd = Head(ex, policy.head.steps, cache=cache)
            hd.setup()
            x = hd.sample(enc, noise.float().cpu(), st)
            out["head_cached" if cache else "head_recomputed"] = float((x - x_ref).abs().max() / x_ref.abs().max())
    return out
