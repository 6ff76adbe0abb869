//! Fixed sinusoidal position tables (ACT's 1D table and DETR's 2D sine embedding).

use candle_core::{Device, Result, Tensor};

/// `(n_positions, dim)` table: `p / 10000^(2⌊j/2⌋/dim)`, sine on even `j`, cosine on odd `j`
/// (ACT's `create_sinusoidal_pos_embedding`).
pub fn sinusoid_table_1d(n_positions: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(n_positions * dim);
    for p in 0..n_positions {
        for j in 0..dim {
            let angle = p as f64 / 10000f64.powf(2.0 * (j / 2) as f64 / dim as f64);
            data.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    Tensor::from_vec(data, (n_positions, dim), device)
}

/// DETR's normalized 2D sine embedding for an `h × w` feature map, `(dim, h, w)` with `dim` even:
/// the first `dim/2` channels encode the row, the last `dim/2` the column.
///
/// Row/column coordinates are the cumulative sums `1..=h` / `1..=w`, normalized by their last value
/// (+1e-6) and scaled by 2π; channel `j` of each half uses frequency `10000^(2⌊j/2⌋/(dim/2))` with sine on
/// even and cosine on odd `j`.
pub fn sine_position_embedding_2d(h: usize, w: usize, dim: usize, device: &Device) -> Result<Tensor> {
    if !dim.is_multiple_of(2) {
        candle_core::bail!("2D sine position embedding needs an even dimension, got {dim}")
    }
    let half = dim / 2;
    let two_pi = 2.0 * std::f64::consts::PI;
    let eps = 1e-6;
    let freq: Vec<f64> = (0..half).map(|j| 10000f64.powf(2.0 * (j / 2) as f64 / half as f64)).collect();
    let encode = |coord: f64, j: usize| -> f32 {
        let v = coord / freq[j];
        (if j.is_multiple_of(2) { v.sin() } else { v.cos() }) as f32
    };
    let mut data = vec![0f32; dim * h * w];
    for y in 0..h {
        let cy = (y + 1) as f64 / (h as f64 + eps) * two_pi;
        for x in 0..w {
            let cx = (x + 1) as f64 / (w as f64 + eps) * two_pi;
            for j in 0..half {
                data[(j * h + y) * w + x] = encode(cy, j);
                data[((half + j) * h + y) * w + x] = encode(cx, j);
            }
        }
    }
    Tensor::from_vec(data, (dim, h, w), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_1d_values() -> Result<()> {
        let t = sinusoid_table_1d(3, 4, &Device::Cpu)?.to_vec2::<f32>()?;
        assert_eq!(t[0], vec![0.0, 1.0, 0.0, 1.0]);
        let p = 2.0f64;
        let expect = [p.sin(), p.cos(), (p / 100.0).sin(), (p / 100.0).cos()];
        for (a, b) in t[2].iter().zip(expect) {
            assert!((*a as f64 - b).abs() < 1e-6);
        }
        Ok(())
    }

    #[test]
    fn embedding_2d_layout() -> Result<()> {
        let (h, w, dim) = (2, 3, 8);
        let e = sine_position_embedding_2d(h, w, dim, &Device::Cpu)?;
        assert_eq!(e.dims(), [dim, h, w]);
        let e = e.to_vec3::<f32>()?;
        // Channel 0 encodes the row only: constant along a row, changing between rows.
        assert_eq!(e[0][0][0], e[0][0][2]);
        assert_ne!(e[0][0][0], e[0][1][0]);
        // Channel dim/2 encodes the column: constant down a column.
        assert_eq!(e[4][0][1], e[4][1][1]);
        let cy = 1.0 / (2.0 + 1e-6) * 2.0 * std::f64::consts::PI;
        assert!((e[0][0][0] as f64 - cy.sin()).abs() < 1e-6);
        assert!((e[1][0][0] as f64 - cy.cos()).abs() < 1e-6);
        // The last row's coordinate is ≈2π.
        assert!((e[1][1][0] as f64 - 1.0).abs() < 1e-4);
        Ok(())
    }
}
