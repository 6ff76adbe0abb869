//! Load balancing across action queries (paper eq. 11).

use candle_core::{Result, Tensor};

/// `KL(p̄ ‖ u) = Σ_m p̄_m log(N p̄_m)` with `p̄` the gates `(B, N)` averaged over the batch; 0 for uniform
/// usage, `log N` when every sample routes to one query. Multiply by `λ_lb` to get `L_LB`.
pub fn load_balance_kl(gates: &Tensor) -> Result<Tensor> {
    let (_b, n) = gates.dims2()?;
    let mean = gates.mean(0)?; // (N)
                               // p log p → 0 as p → 0; the clamp keeps log finite for an unused query without changing the value.
    let log_term = (mean.clamp(1e-12, f64::INFINITY)? * n as f64)?.log()?;
    (mean * log_term)?.sum_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn uniform_is_zero_and_collapsed_is_log_n() -> Result<()> {
        let dev = Device::Cpu;
        let n = 8;
        let uniform = Tensor::full(1.0f32 / n as f32, (4, n), &dev)?;
        assert!(load_balance_kl(&uniform)?.to_scalar::<f32>()?.abs() < 1e-6);
        let mut collapsed = vec![0f32; 4 * n];
        for b in 0..4 {
            collapsed[b * n + 3] = 1.0;
        }
        let collapsed = Tensor::from_vec(collapsed, (4, n), &dev)?;
        let kl = load_balance_kl(&collapsed)?.to_scalar::<f32>()?;
        assert!((kl - (n as f32).ln()).abs() < 1e-5, "collapsed KL {kl} != log N");
        // Per-sample one-hot gates that together use every query evenly are balanced.
        let spread = Tensor::eye(n, candle_core::DType::F32, &dev)?;
        assert!(load_balance_kl(&spread)?.to_scalar::<f32>()?.abs() < 1e-6);
        Ok(())
    }
}
