//! 3-D position ids of the Qwen3-VL prompt (`get_rope_index`, docs/REFERENCE.md §6.2) and the
//! interleaved-MRoPE angle tables built from them (§6.3).

use crate::error::{ModelError, Result};
use worldtokens_loader::TextConfig;

/// (t, h, w) position of every prompt token. Text tokens get (p, p, p) from a running counter; the
/// pad tokens of an image with merged grid (t, h, w) get (s + t_i, s + r, s + c) where s is the
/// counter at the image, after which the counter is one past the largest position used.
pub fn position_ids(
    input_ids: &[u32],
    image_token_id: u32,
    grids: &[[usize; 3]],
    merge: usize,
) -> Result<[Vec<i64>; 3]> {
    let mut pos: [Vec<i64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut next = 0i64;
    let mut i = 0;
    let mut image = 0;
    while i < input_ids.len() {
        if input_ids[i] != image_token_id {
            for p in pos.iter_mut() {
                p.push(next);
            }
            next += 1;
            i += 1;
            continue;
        }
        let g = grids.get(image).ok_or_else(|| {
            ModelError::Input(format!("the prompt has more image blocks than the {} images given", grids.len()))
        })?;
        let (t, h, w) = (g[0], g[1] / merge.max(1), g[2] / merge.max(1));
        let count = t.saturating_mul(h).saturating_mul(w);
        // An empty merged grid would never advance past its image token.
        if count == 0 || count > input_ids.len() - i || input_ids[i..i + count].iter().any(|&id| id != image_token_id) {
            return Err(ModelError::Input(format!(
                "image {image} needs {count} consecutive image tokens at prompt position {i}"
            )));
        }
        for ti in 0..t {
            for r in 0..h {
                for c in 0..w {
                    pos[0].push(next + ti as i64);
                    pos[1].push(next + r as i64);
                    pos[2].push(next + c as i64);
                }
            }
        }
        next += t.max(h).max(w) as i64;
        i += count;
        image += 1;
    }
    if image != grids.len() {
        return Err(ModelError::Input(format!("{} images given but the prompt has {image} image blocks", grids.len())));
    }
    Ok(pos)
}

/// Which position axis (0 = t, 1 = h, 2 = w) frequency index j uses under interleaved MRoPE.
pub fn mrope_axis(j: usize, section: [usize; 3]) -> usize {
    if j % 3 == 1 && j < 3 * section[1] {
        1
    } else if j % 3 == 2 && j < 3 * section[2] {
        2
    } else {
        0
    }
}

/// (cos, sin) tables of shape (S, head_dim/2): angle_j = pos_axis(j) · θ^(−2j/head_dim), formed in
/// f32 like the reference, cos/sin of that f32 angle.
pub fn mrope_tables(pos: &[Vec<i64>; 3], cfg: &TextConfig) -> (Vec<f32>, Vec<f32>) {
    let half = cfg.head_dim / 2;
    let theta = cfg.rope_theta as f32;
    let inv: Vec<f32> = (0..half).map(|j| 1.0 / theta.powf((2 * j) as f32 / cfg.head_dim as f32)).collect();
    let angles = (0..pos[0].len())
        .flat_map(|s| inv.iter().enumerate().map(move |(j, &f)| pos[mrope_axis(j, cfg.mrope_section)][s] as f32 * f));
    cos_sin(angles)
}

/// cos and sin tables of f32 angles (each evaluated in f64 of the f32 angle, then rounded).
pub(crate) fn cos_sin(angles: impl Iterator<Item = f32>) -> (Vec<f32>, Vec<f32>) {
    angles.map(|a| ((a as f64).cos() as f32, (a as f64).sin() as f32)).unzip()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_view_layout_of_the_spec() {
        // docs/REFERENCE.md §6.2: two 8×8 merged images, then text at idx − 112.
        let (img, vs, ve) = (151655, 151652, 151653);
        let mut ids = vec![151644, 872, 198, vs];
        ids.extend(std::iter::repeat_n(img, 64));
        ids.extend([ve, vs]);
        ids.extend(std::iter::repeat_n(img, 64));
        ids.extend([ve, 1, 2, 3]);
        let p = position_ids(&ids, img, &[[1, 16, 16], [1, 16, 16]], 2).unwrap();
        assert_eq!(&p[0][..4], &[0, 1, 2, 3]);
        assert_eq!((p[0][4], p[1][4], p[2][4]), (4, 4, 4));
        assert_eq!((p[0][67], p[1][67], p[2][67]), (4, 11, 11));
        assert_eq!(p[0][68], 12);
        assert_eq!((p[0][70], p[1][70]), (14, 14));
        assert_eq!(p[0][134], 22);
        assert_eq!(p[0][135], 23);
        assert!(position_ids(&ids, img, &[[1, 16, 16]], 2).is_err());
    }

    #[test]
    fn interleaved_axis_rule() {
        // [24, 20, 20]: H at 1, 4, …, 58; W at 2, 5, …, 59; T elsewhere.
        let axes: Vec<usize> = (0..64).map(|j| mrope_axis(j, [24, 20, 20])).collect();
        assert_eq!(axes.iter().filter(|&&a| a == 0).count(), 24);
        assert_eq!((axes[58], axes[59], axes[60], axes[61]), (1, 2, 0, 0));
        // [2, 3, 3] gives 3 T, 3 H, 2 W (the rule, not the names).
        let axes: Vec<usize> = (0..8).map(|j| mrope_axis(j, [2, 3, 3])).collect();
        assert_eq!(axes, [0, 1, 2, 0, 1, 2, 0, 1]);
    }
}
