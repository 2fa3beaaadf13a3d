//! The Qwen3-VL vision tower (docs/REFERENCE.md §5): patch embedding as a GEMM, the bilinearly
//! resampled learned position embedding, 2-D RoPE, per-image bidirectional attention, DeepStack
//! taps and the patch merger, recorded as one graph for a fixed set of image grids.
//!
//! What depends only on the grids (position embeddings, RoPE angles, attention segments) is
//! computed on the host when the graph is recorded.

use crate::error::{ModelError, Result};
use crate::layers::{Heads, Input, LayerNorm, Linear, Live, Load, Mlp, Mode, Weights};
use std::sync::Arc;
use worldtokens_engine::kernels::{self, Activation, Epilogue, FiniteFlag, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::{Checkpoint, VisionConfig};

const EPS: f32 = 1e-6;

/// Bidirectional attention with one fused `qkv` projection and 2-D RoPE on q and k.
struct VisionAttention<M: Mode> {
    qkv: Linear<M>,
    proj: Linear<M>,
    heads: Heads,
}

struct Block<M: Mode> {
    norm1: LayerNorm<M>,
    norm2: LayerNorm<M>,
    attn: VisionAttention<M>,
    mlp: Mlp<M>,
}

impl<M: Mode> Block<M> {
    /// Declared in the checkpoint's order: both norms, then attention, then the MLP.
    fn new(w: &impl Weights<Mode = M>, c: &VisionConfig) -> Result<Block<M>> {
        let d = c.hidden_size;
        Ok(Block {
            norm1: LayerNorm::new(&w.pp("norm1"), d, EPS)?,
            norm2: LayerNorm::new(&w.pp("norm2"), d, EPS)?,
            attn: VisionAttention {
                qkv: Linear::biased(&w.pp("attn.qkv"), 3 * d, d)?,
                proj: Linear::biased(&w.pp("attn.proj"), d, d)?,
                heads: Heads::split(d, c.num_heads),
            },
            mlp: Mlp::new(&w.pp("mlp"), ["linear_fc1", "linear_fc2"], d, c.intermediate_size, d, Activation::GeluTanh)?,
        })
    }
}

/// A patch merger: LayerNorm (before or after the 2×2 shuffle), fc1, GELU (erf), fc2.
struct Merger<M: Mode> {
    norm: LayerNorm<M>,
    mlp: Mlp<M>,
    /// DeepStack mergers normalize after the 2×2 shuffle (over 4·D), the final one before (over D).
    post_shuffle: bool,
}

impl<M: Mode> Merger<M> {
    fn new(w: &impl Weights<Mode = M>, c: &VisionConfig, post_shuffle: bool) -> Result<Merger<M>> {
        let wide = c.hidden_size * c.spatial_merge_size * c.spatial_merge_size;
        Ok(Merger {
            norm: LayerNorm::new(&w.pp("norm"), if post_shuffle { wide } else { c.hidden_size }, EPS)?,
            mlp: Mlp::new(w, ["linear_fc1", "linear_fc2"], wide, wide, c.out_hidden_size, Activation::GeluErf)?,
            post_shuffle,
        })
    }
}

pub struct Vision<M: Mode = Live> {
    pub cfg: VisionConfig,
    patch_embed: Linear<M>,
    /// The learned position table, kept on the host: it is resampled per grid at record time.
    pos_embed: M::Host,
    blocks: Vec<Block<M>>,
    merger: Merger<M>,
    deepstack_merger_list: Vec<Merger<M>>,
}

/// The graph's inputs and outputs for one set of grids.
pub struct VisionIo {
    /// (N, C·T·P·P) patches, to be written before each run.
    pub pixel_values: Tensor,
    /// (N/4, out_hidden_size) image embeddings.
    pub image_embeds: Tensor,
    /// One (N/4, out_hidden_size) tensor per DeepStack tap.
    pub deepstack: Vec<Tensor>,
}

/// The tower's intermediate tensors for N patches.
struct Scratch {
    hidden: Tensor,
    normed: Tensor,
    qkv: Tensor,
    attention: Tensor,
    mlp: Tensor,
    /// (N/4, 4·D) the merger's hidden layer.
    merged_hidden: Tensor,
}

impl Scratch {
    fn new(e: &Engine, c: &VisionConfig, n: usize) -> Result<Scratch> {
        let (d, m2) = (c.hidden_size, c.spatial_merge_size * c.spatial_merge_size);
        let z = |name: &str, shape: &[usize]| e.zeros(&format!("vision.{name}"), shape);
        Ok(Scratch {
            hidden: z("hidden", &[n, d])?,
            normed: z("normed", &[n, d])?,
            qkv: z("qkv", &[n, 3 * d])?,
            attention: z("attention", &[n, d])?,
            mlp: z("mlp", &[n, c.intermediate_size])?,
            merged_hidden: z("merger.hidden", &[n / m2, d * m2])?,
        })
    }
}

/// The 2-D RoPE tables of the grids (per patch, merge-block order).
struct Rope {
    cos: Tensor,
    sin: Tensor,
}

fn file_dtype(d: worldtokens_loader::FileDtype) -> DType {
    match d {
        worldtokens_loader::FileDtype::BF16 => DType::BF16,
        worldtokens_loader::FileDtype::F16 => DType::F16,
        _ => DType::F32,
    }
}

impl<M: Mode> Vision<M> {
    /// The tower under `w` (`model.visual`), declared in the checkpoint's order.
    pub fn new(w: &impl Weights<Mode = M>, cfg: &VisionConfig) -> Result<Vision<M>> {
        let (d, p, t) = (cfg.hidden_size, cfg.patch_size, cfg.temporal_patch_size);
        Ok(Vision {
            cfg: cfg.clone(),
            patch_embed: Linear::new(&w.pp("patch_embed.proj"), d, &[3, t, p, p], true)?,
            pos_embed: w.host("pos_embed.weight", &[cfg.num_position_embeddings, d])?,
            blocks: (0..cfg.depth).map(|i| Block::new(&w.pp(format!("blocks.{i}")), cfg)).collect::<Result<_>>()?,
            merger: Merger::new(&w.pp("merger"), cfg, false)?,
            deepstack_merger_list: (0..cfg.deepstack_visual_indexes.len())
                .map(|j| Merger::new(&w.pp(format!("deepstack_merger_list.{j}")), cfg, true))
                .collect::<Result<_>>()?,
        })
    }
}

impl Block<Live> {
    fn record(&self, rec: &mut Recorder, mask: Mask, rope: &Rope, s: &Scratch, flag: Option<FiniteFlag>) -> Result<()> {
        let x = &s.hidden;
        let a = &self.attn;
        let d = a.heads.q_width();
        a.qkv.record_input(rec, Input::normed(x, self.norm1.spec(), flag), &s.qkv, Epilogue::NONE)?;
        let (q, k, v) = (s.qkv.slice_cols(0, d)?, s.qkv.slice_cols(d, d)?, s.qkv.slice_cols(2 * d, d)?);
        // 2-D RoPE on the adjacent q and k columns: fused into the attention kernel where it can
        // (flash), else one rotation over their 2·heads heads before it.
        let qk = s.qkv.slice_cols(0, 2 * d)?;
        let prep = kernels::QkPrep { qk: &qk, cos: &rope.cos, sin: &rope.sin, norm: None };
        let spec = kernels::Attention { prep: Some(prep), ..a.heads.spec(mask) };
        kernels::attention(rec, &spec, &q, &k, &v, &s.attention)?;
        a.proj.record(rec, &s.attention, x, Epilogue::RESIDUAL)?;
        self.mlp.record_input(rec, Input::normed(x, self.norm2.spec(), flag), &s.mlp, x, Epilogue::RESIDUAL)
    }
}

impl Merger<Live> {
    /// The shuffle is a view: rows are already in merge-block order.
    fn record(&self, rec: &mut Recorder, s: &Scratch, out: &Tensor, flag: Option<FiniteFlag>) -> Result<()> {
        let wide = s.merged_hidden.shape().to_vec();
        if self.post_shuffle {
            // DeepStack mergers norm the shuffled rows: the norm fuses into fc1.
            let shuffled = s.hidden.reshape(&wide)?;
            return self.mlp.record_input(
                rec,
                Input::normed(&shuffled, self.norm.spec(), flag),
                &s.merged_hidden,
                out,
                Epilogue::NONE,
            );
        }
        // The final merger norms each patch before the shuffle, over D, not fc1's 4·D inputs.
        self.norm.record_flagged(rec, &s.hidden, &s.normed, flag)?;
        self.mlp.record(rec, &s.normed.reshape(&wide)?, &s.merged_hidden, out, Epilogue::NONE)
    }
}

impl Vision {
    /// Load `model.visual.*` from a checkpoint, matrices stored in `dtype`.
    pub fn load(e: &Engine, ck: &Arc<Checkpoint>, cfg: &VisionConfig, dtype: DType) -> Result<Vision> {
        Vision::new(&Load::new(e, ck, dtype).pp("model.visual"), cfg)
    }

    /// Record the tower for images of these (t, h, w) patch grids, in prompt order.
    pub fn record(&self, rec: &mut Recorder, grids: &[[usize; 3]]) -> Result<VisionIo> {
        self.record_checked(rec, grids, None)
    }

    /// [`Self::record`], raising `flag` when a norm of the tower reads a non-finite value.
    pub fn record_checked(
        &self,
        rec: &mut Recorder,
        grids: &[[usize; 3]],
        flag: Option<FiniteFlag>,
    ) -> Result<VisionIo> {
        let e = rec.engine();
        let c = &self.cfg;
        let m = c.spatial_merge_size;
        for g in grids {
            if g.contains(&0) || g[1] % m != 0 || g[2] % m != 0 {
                return Err(ModelError::Input(format!(
                    "image grid {g:?} must be non-empty and a multiple of {m} in h and w"
                )));
            }
        }
        let n: usize = grids.iter().map(|g| g.iter().product::<usize>()).sum();
        let (d, hd) = (c.hidden_size, c.hidden_size / c.num_heads);
        let pixel_values =
            e.zeros("vision.pixel_values", &[n, 3 * c.temporal_patch_size * c.patch_size * c.patch_size])?;
        let s = Scratch::new(e, c, n)?;
        let out = |name: String| e.zeros(&name, &[n / (m * m), c.out_hidden_size]);
        let image_embeds = out("vision.image_embeds".into())?;
        let deepstack: Vec<Tensor> = (0..self.deepstack_merger_list.len())
            .map(|j| out(format!("vision.deepstack.{j}")))
            .collect::<Result<_, _>>()?;
        let pos = e.upload("vision.pos_embed", &[n, d], &self.position_embeddings(grids)?)?;
        let (cos, sin) = rope_tables(grids, hd, m);
        let rope = Rope {
            cos: e.upload("vision.rope.cos", &[n, hd / 2], &cos)?,
            sin: e.upload("vision.rope.sin", &[n, hd / 2], &sin)?,
        };
        // One segment per image frame: patches never attend across images or frames.
        let lengths: Vec<usize> = grids.iter().flat_map(|g| std::iter::repeat_n(g[1] * g[2], g[0])).collect();
        let ranges = Mask::segments(&lengths);

        rec.region("vision");
        self.patch_embed.record(rec, &pixel_values, &s.hidden, Epilogue::NONE)?;
        kernels::axpy(rec, 1.0, &pos, &s.hidden)?;
        let mut taps =
            c.deepstack_visual_indexes.iter().zip(self.deepstack_merger_list.iter().zip(&deepstack)).peekable();
        for (i, b) in self.blocks.iter().enumerate() {
            b.record(rec, Mask { ranges: Some(&ranges), ..Default::default() }, &rope, &s, flag)?;
            if let Some((_, (merger, out))) = taps.next_if(|(&tap, _)| tap == i) {
                merger.record(rec, &s, out, flag)?;
            }
        }
        self.merger.record(rec, &s, &image_embeds, flag)?;
        Ok(VisionIo { pixel_values, image_embeds, deepstack })
    }

    /// The learned position table resampled bilinearly to each grid, in merge-block order and
    /// repeated per frame, computed like the reference (`fast_pos_embed_interpolate`): f32
    /// coordinates and weights, the products and sums rounded in the table's dtype.
    fn position_embeddings(&self, grids: &[[usize; 3]]) -> Result<Vec<f32>> {
        let d = self.cfg.hidden_size;
        let side = (self.cfg.num_position_embeddings as f64).sqrt() as usize;
        let data = self.pos_embed.data()?;
        let (table, dtype) = (data.to_f32()?, file_dtype(data.dtype));
        let r = |v: f32| dtype.round(v);
        let m = self.cfg.spatial_merge_size;
        let mut out = Vec::new();
        for g in grids {
            let (t, gh, gw) = (g[0], g[1], g[2]);
            let ys = linspace(0.0, (side - 1) as f32, gh);
            let xs = linspace(0.0, (side - 1) as f32, gw);
            let mut frame = vec![0f32; gh * gw * d];
            for (row, &y) in ys.iter().enumerate() {
                let (y0, dy) = (y as usize, y - (y as usize) as f32);
                let y1 = (y0 + 1).min(side - 1);
                for (col, &xv) in xs.iter().enumerate() {
                    let (x0, dx) = (xv as usize, xv - (xv as usize) as f32);
                    let x1 = (x0 + 1).min(side - 1);
                    let corners = [
                        (y0 * side + x0, r((1.0 - dy) * (1.0 - dx))),
                        (y0 * side + x1, r((1.0 - dy) * dx)),
                        (y1 * side + x0, r(dy * (1.0 - dx))),
                        (y1 * side + x1, r(dy * dx)),
                    ];
                    let o = &mut frame[(row * gw + col) * d..(row * gw + col + 1) * d];
                    for (k, (idx, wgt)) in corners.iter().enumerate() {
                        let src = &table[idx * d..(idx + 1) * d];
                        for c in 0..d {
                            let term = r(src[c] * wgt);
                            o[c] = if k == 0 { term } else { r(o[c] + term) };
                        }
                    }
                }
            }
            // Merge-block order, then one copy per frame.
            let mut ordered = Vec::with_capacity(frame.len());
            for (row, col) in merge_order(gh, gw, m) {
                ordered.extend_from_slice(&frame[(row * gw + col) * d..(row * gw + col + 1) * d]);
            }
            for _ in 0..t {
                out.extend_from_slice(&ordered);
            }
        }
        Ok(out)
    }
}

/// Patch (row, col) coordinates in merge-block order: blocks row-major, patches inside a block
/// row-major (docs/REFERENCE.md §3.5).
fn merge_order(gh: usize, gw: usize, m: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..gh / m).flat_map(move |br| {
        (0..gw / m).flat_map(move |bc| (0..m).flat_map(move |ir| (0..m).map(move |ic| (br * m + ir, bc * m + ic))))
    })
}

/// `torch.linspace(start, end, steps)` in f32: the first half counts up from `start`, the second
/// down from `end`, as PyTorch's CPU kernel does.
fn linspace(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps).map(|i| if i < half { start + step * i as f32 } else { end - step * (steps - i - 1) as f32 }).collect()
}

/// cos/sin tables of the vision 2-D RoPE: per patch, the angles [row·inv, col·inv] with
/// inv_i = 1 / 10000^(2i / (head_dim/2)), i < head_dim/4 (rotary dim head_dim/2, in f32 like the
/// reference), in merge-block order and repeated per frame.
fn rope_tables(grids: &[[usize; 3]], head_dim: usize, m: usize) -> (Vec<f32>, Vec<f32>) {
    let dim = head_dim / 2;
    let inv: Vec<f32> = (0..dim / 2).map(|i| 1.0 / 10000f32.powf((2 * i) as f32 / dim as f32)).collect();
    let angles = grids.iter().flat_map(|g| {
        let inv = &inv;
        (0..g[0]).flat_map(move |_| {
            merge_order(g[1], g[2], m).flat_map(move |(row, col)| {
                [row, col].into_iter().flat_map(move |pos| inv.iter().map(move |&f| pos as f32 * f))
            })
        })
    });
    super::positions::cos_sin(angles)
}

#[cfg(test)]
mod tests {
    #[test]
    fn linspace_matches_torch_shape() {
        let v = super::linspace(0.0, 47.0, 16);
        assert_eq!((v[0], v[15]), (0.0, 47.0));
        assert!((v[1] - 3.1333334).abs() < 1e-6);
        assert_eq!(super::linspace(0.0, 47.0, 1), vec![0.0]);
    }

    #[test]
    fn merge_order_groups_blocks() {
        let v: Vec<_> = super::merge_order(2, 4, 2).collect();
        assert_eq!(v, [(0, 0), (0, 1), (1, 0), (1, 1), (0, 2), (0, 3), (1, 2), (1, 3)]);
    }
}
