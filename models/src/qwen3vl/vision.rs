//! The Qwen3-VL vision tower (policy-reference.md §2): patch embedding as a GEMM, the bilinearly
//! resampled learned position embedding, 2-D RoPE, per-image bidirectional attention, DeepStack
//! taps and the patch merger, recorded as one graph for a fixed set of image grids.
//!
//! What depends only on the grids (position embeddings, RoPE angles, attention segments) is
//! computed on the host when the graph is recorded.

use crate::error::{ModelError, Result};
use crate::weights::{LayerNorm, Linear};
use worldtokens_engine::kernels::{self, Activation, Attention, Epilogue, Mask};
use worldtokens_engine::{DType, Engine, Recorder, Tensor};
use worldtokens_loader::{Checkpoint, VisionConfig};

const EPS: f32 = 1e-6;

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

struct Merger {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    /// DeepStack mergers normalize after the 2×2 shuffle (over 4·D), the final one before (over D).
    post_shuffle: bool,
}

pub struct Vision {
    pub cfg: VisionConfig,
    patch: Linear,
    /// The learned position table, kept on the host: it is resampled per grid at record time.
    pos_table: Vec<f32>,
    /// The table's dtype in the checkpoint: the reference rounds the interpolation in it.
    pos_dtype: DType,
    blocks: Vec<Block>,
    merger: Merger,
    deepstack: Vec<Merger>,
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

fn file_dtype(d: worldtokens_loader::FileDtype) -> DType {
    match d {
        worldtokens_loader::FileDtype::BF16 => DType::BF16,
        worldtokens_loader::FileDtype::F16 => DType::F16,
        _ => DType::F32,
    }
}

impl Vision {
    /// Load `model.visual.*` from a checkpoint, matrices stored in `dtype`.
    pub fn load(e: &Engine, ck: &Checkpoint, cfg: &VisionConfig, dtype: DType) -> Result<Vision> {
        let s = ck.scope("model.visual");
        let d = cfg.hidden_size;
        let (p, t) = (cfg.patch_size, cfg.temporal_patch_size);
        let m2 = cfg.spatial_merge_size * cfg.spatial_merge_size;
        let patch = Linear::load(e, &s.pp("patch_embed.proj"), d, &[3, t, p, p], true, dtype)?;
        let pos = s.expect("pos_embed.weight", &[cfg.num_position_embeddings, d])?;
        let blocks = (0..cfg.depth)
            .map(|i| {
                let b = s.pp(format!("blocks.{i}"));
                Ok(Block {
                    norm1: LayerNorm::load(e, &b.pp("norm1"), d)?,
                    qkv: Linear::load(e, &b.pp("attn.qkv"), 3 * d, &[d], true, dtype)?,
                    proj: Linear::load(e, &b.pp("attn.proj"), d, &[d], true, dtype)?,
                    norm2: LayerNorm::load(e, &b.pp("norm2"), d)?,
                    fc1: Linear::load(e, &b.pp("mlp.linear_fc1"), cfg.intermediate_size, &[d], true, dtype)?,
                    fc2: Linear::load(e, &b.pp("mlp.linear_fc2"), d, &[cfg.intermediate_size], true, dtype)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let merger = |sc: worldtokens_loader::Scope, post_shuffle: bool| -> Result<Merger> {
            let wide = d * m2;
            Ok(Merger {
                norm: LayerNorm::load(e, &sc.pp("norm"), if post_shuffle { wide } else { d })?,
                fc1: Linear::load(e, &sc.pp("linear_fc1"), wide, &[wide], true, dtype)?,
                fc2: Linear::load(e, &sc.pp("linear_fc2"), cfg.out_hidden_size, &[wide], true, dtype)?,
                post_shuffle,
            })
        };
        let deepstack = (0..cfg.deepstack_visual_indexes.len())
            .map(|j| merger(s.pp(format!("deepstack_merger_list.{j}")), true))
            .collect::<Result<Vec<_>>>()?;
        Ok(Vision {
            cfg: cfg.clone(),
            patch,
            pos_table: pos.to_f32()?,
            pos_dtype: file_dtype(pos.dtype),
            blocks,
            merger: merger(s.pp("merger"), false)?,
            deepstack,
        })
    }

    /// Record the tower for images of these (t, h, w) patch grids, in prompt order.
    pub fn record(&self, rec: &mut Recorder, grids: &[[usize; 3]]) -> Result<VisionIo> {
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
        let (d, heads) = (c.hidden_size, c.num_heads);
        let hd = d / heads;
        let (nm, wide) = (n / (m * m), d * m * m);
        let pixel_values =
            e.zeros("vision.pixel_values", &[n, 3 * c.temporal_patch_size * c.patch_size * c.patch_size])?;
        let x = e.zeros("vision.hidden", &[n, d])?;
        let h = e.zeros("vision.normed", &[n, d])?;
        let qkv = e.zeros("vision.qkv", &[n, 3 * d])?;
        let att = e.zeros("vision.attention", &[n, d])?;
        let mlp = e.zeros("vision.mlp", &[n, c.intermediate_size])?;
        let merged_norm = e.zeros("vision.merger.normed", &[nm, wide])?;
        let merged_mid = e.zeros("vision.merger.hidden", &[nm, wide])?;
        let image_embeds = e.zeros("vision.image_embeds", &[nm, c.out_hidden_size])?;
        let deepstack: Vec<Tensor> = (0..self.deepstack.len())
            .map(|j| e.zeros(&format!("vision.deepstack.{j}"), &[nm, c.out_hidden_size]))
            .collect::<Result<_, _>>()?;
        let pos = e.upload("vision.pos_embed", &[n, d], &self.position_embeddings(grids))?;
        let (cos, sin) = rope_tables(grids, hd, m);
        let cos = e.upload("vision.rope.cos", &[n, hd / 2], &cos)?;
        let sin = e.upload("vision.rope.sin", &[n, hd / 2], &sin)?;
        // One segment per image frame: patches never attend across images or frames.
        let lengths: Vec<usize> = grids.iter().flat_map(|g| std::iter::repeat_n(g[1] * g[2], g[0])).collect();
        let ranges = Mask::segments(&lengths);
        let spec = Attention {
            heads,
            kv_heads: heads,
            head_dim: hd,
            scale: 1.0 / (hd as f32).sqrt(),
            mask: Mask { ranges: Some(&ranges), ..Default::default() },
        };

        rec.region("vision");
        kernels::linear(rec, &pixel_values, &self.patch.weight, self.patch.bias.as_ref(), &x, Epilogue::NONE)?;
        kernels::axpy(rec, 1.0, &pos, &x)?;
        let mut tap = 0;
        for (i, b) in self.blocks.iter().enumerate() {
            kernels::layer_norm(rec, &x, Some(&b.norm1.weight), Some(&b.norm1.bias), EPS, &h)?;
            kernels::linear(rec, &h, &b.qkv.weight, b.qkv.bias.as_ref(), &qkv, Epilogue::NONE)?;
            let (q, k, v) = (qkv.slice_cols(0, d)?, qkv.slice_cols(d, d)?, qkv.slice_cols(2 * d, d)?);
            kernels::rope(rec, &q, heads, hd, &cos, &sin)?;
            kernels::rope(rec, &k, heads, hd, &cos, &sin)?;
            kernels::attention(rec, &spec, &q, &k, &v, &att)?;
            kernels::linear(rec, &att, &b.proj.weight, b.proj.bias.as_ref(), &x, Epilogue::RESIDUAL)?;
            kernels::layer_norm(rec, &x, Some(&b.norm2.weight), Some(&b.norm2.bias), EPS, &h)?;
            kernels::linear(rec, &h, &b.fc1.weight, b.fc1.bias.as_ref(), &mlp, Epilogue::act(Activation::GeluTanh))?;
            kernels::linear(rec, &mlp, &b.fc2.weight, b.fc2.bias.as_ref(), &x, Epilogue::RESIDUAL)?;
            if c.deepstack_visual_indexes.get(tap) == Some(&i) {
                self.merge(rec, &self.deepstack[tap], &x, &h, &merged_norm, &merged_mid, &deepstack[tap])?;
                tap += 1;
            }
        }
        self.merge(rec, &self.merger, &x, &h, &merged_norm, &merged_mid, &image_embeds)?;
        Ok(VisionIo { pixel_values, image_embeds, deepstack })
    }

    /// A patch merger: LayerNorm (before or after the 2×2 shuffle), fc1, GELU (erf), fc2. The
    /// shuffle is a view: rows are already in merge-block order.
    #[allow(clippy::too_many_arguments)]
    fn merge(
        &self,
        rec: &mut Recorder,
        mg: &Merger,
        x: &Tensor,
        h: &Tensor,
        normed: &Tensor,
        mid: &Tensor,
        out: &Tensor,
    ) -> Result<()> {
        let wide = normed.shape().to_vec();
        let input = if mg.post_shuffle {
            kernels::layer_norm(rec, &x.reshape(&wide)?, Some(&mg.norm.weight), Some(&mg.norm.bias), EPS, normed)?;
            normed.clone()
        } else {
            kernels::layer_norm(rec, x, Some(&mg.norm.weight), Some(&mg.norm.bias), EPS, h)?;
            h.reshape(&wide)?
        };
        kernels::linear(rec, &input, &mg.fc1.weight, mg.fc1.bias.as_ref(), mid, Epilogue::act(Activation::GeluErf))?;
        kernels::linear(rec, mid, &mg.fc2.weight, mg.fc2.bias.as_ref(), out, Epilogue::NONE)?;
        Ok(())
    }

    /// The learned position table resampled bilinearly to each grid, in merge-block order and
    /// repeated per frame, computed like the reference (`fast_pos_embed_interpolate`): f32
    /// coordinates and weights, the products and sums rounded in the table's dtype.
    fn position_embeddings(&self, grids: &[[usize; 3]]) -> Vec<f32> {
        let d = self.cfg.hidden_size;
        let side = (self.cfg.num_position_embeddings as f64).sqrt() as usize;
        let r = |v: f32| self.pos_dtype.round(v);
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
                        let src = &self.pos_table[idx * d..(idx + 1) * d];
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
        out
    }
}

/// Patch (row, col) coordinates in merge-block order: blocks row-major, patches inside a block
/// row-major (policy-reference.md §2.1).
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
