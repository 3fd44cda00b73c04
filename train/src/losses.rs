//! The paper's losses ("Learning"), in forms whose candle 0.11 gradients are correct:
//! binary cross-entropy as relu(x) − x·t + log(1 + e^−|x|) (candle's own overflows near ±40),
//! log_softmax + nll (softmax_last_dim has no gradient), index_select gathers (scatter's is
//! wrong). Each is a function of tensors, gradient-checked against finite differences.

use candle_core::{DType, Result, Tensor, D};

/// Stable per-element binary cross-entropy of logits `x` against targets `t` (0 or 1).
pub fn bce(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let softplus = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (x.relu()? - (x * t)?)? + softplus
}

/// Classification with online hard negative mining: BCE of the positives plus mean BCE of the
/// `k` negatives with the highest loss (chosen without gradient; the chosen ones carry it).
///
/// `groups` splits the positives into consecutive runs of these lengths (one per class); the
/// positive term is the mean over runs of each run's mean, so that a rare class's few positives
/// weigh as much as a common class's many. One run holding them all is the plain mean.
pub fn bce_ohnm(
    pos_logits: &Tensor,
    groups: &[usize],
    neg_logits: &Tensor,
    k: usize,
) -> Result<Tensor> {
    let zero = Tensor::zeros((), pos_logits.dtype(), pos_logits.device())?;
    let p = pos_logits.elem_count();
    if groups.iter().sum::<usize>() != p {
        candle_core::bail!("bce_ohnm: groups {groups:?} do not cover the {p} positives");
    }
    let runs: Vec<(usize, usize)> = groups
        .iter()
        .scan(0, |start, &len| {
            let r = (*start, len);
            *start += len;
            Some(r)
        })
        .filter(|&(_, len)| len > 0)
        .collect();
    let pos = if runs.is_empty() {
        zero.clone()
    } else {
        let all = bce(pos_logits, &pos_logits.ones_like()?)?;
        let means = runs
            .iter()
            .map(|&(start, len)| all.narrow(0, start, len)?.mean_all())
            .collect::<Result<Vec<_>>>()?;
        (Tensor::stack(&means, 0)?.sum_all()? / runs.len() as f64)?
    };
    let n = neg_logits.elem_count();
    if n == 0 || k == 0 {
        return Ok(pos);
    }
    let neg_all = bce(neg_logits, &neg_logits.zeros_like()?)?;
    let values: Vec<f64> = neg_all.detach().to_dtype(DType::F64)?.to_vec1()?;
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_by(|&a, &b| values[b as usize].total_cmp(&values[a as usize]));
    order.truncate(k.min(n));
    let idx = Tensor::from_vec(order, k.min(n), neg_logits.device())?;
    pos + neg_all.index_select(&idx, 0)?.mean_all()?
}

/// IoU loss (1 − IoU) of predicted boxes against targets, in each target's own frame.
/// `pred`, `target`: (P, 4) = dx, dy, log w, log l; `yaw`: (P,) target headings.
pub fn iou_loss(pred: &Tensor, target: &Tensor, yaw: &Tensor) -> Result<Tensor> {
    let col = |t: &Tensor, j: usize| t.narrow(1, j, 1)?.squeeze(1);
    let (ox, oy) = (
        (col(pred, 0)? - col(target, 0)?)?,
        (col(pred, 1)? - col(target, 1)?)?,
    );
    let (s, c) = (yaw.sin()?, yaw.cos()?);
    // Offset of the predicted centre along the target's length and width axes.
    let ex = ((&ox * &c)? + (&oy * &s)?)?;
    let ey = ((&oy * &c)? - (&ox * &s)?)?;
    let (pw, pl) = (col(pred, 2)?.exp()?, col(pred, 3)?.exp()?);
    let (tw, tl) = (col(target, 2)?.exp()?, col(target, 3)?.exp()?);
    let overlap = |e: &Tensor, p: &Tensor, t: &Tensor| -> Result<Tensor> {
        let hi = (e + (p * 0.5)?)?.minimum(&(t * 0.5)?)?;
        let lo = (e - (p * 0.5)?)?.maximum(&(t * -0.5)?)?;
        (hi - lo)?.relu()
    };
    let inter = (overlap(&ex, &pl, &tl)? * overlap(&ey, &pw, &tw)?)?;
    let union = (((&pl * &pw)? + (&tl * &tw)?)? - &inter)?;
    let iou = (inter / union)?;
    (iou.neg()? + 1.0)?.mean_all()
}

/// Smooth L1 (β = 1), mean over elements.
pub fn smooth_l1(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let d = (pred - target)?.abs()?;
    let small = d.minimum(1.0)?;
    ((small.sqr()? * 0.5)? + (d - 1.0)?.relu()?)?.mean_all()
}

/// Eq. (1) scores of every point against every prototype, with U appended as the last column:
/// `phi` (N, F), `mu` (K, F), `log_var` (K,), `u` (1,) → (N, K + 1).
pub fn association_scores(
    phi: &Tensor,
    mu: &Tensor,
    log_var: &Tensor,
    u: &Tensor,
) -> Result<Tensor> {
    let f = phi.dim(1)? as f64;
    let n = phi.dim(0)?;
    let k = mu.dim(0)?;
    let d2 = phi
        .sqr()?
        .sum_keepdim(1)?
        .broadcast_sub(&(phi.matmul(&mu.t()?)? * 2.0)?)?
        .broadcast_add(&mu.sqr()?.sum(1)?.reshape((1, k))?)?;
    let inv = (log_var.neg()?.exp()? * 0.5)?.reshape((1, k))?;
    let scores = (d2
        .broadcast_mul(&inv)?
        .neg()?
        .broadcast_sub(&(log_var * (f / 2.0))?.reshape((1, k))?))?;
    Tensor::cat(
        &[
            scores,
            u.reshape((1, 1))?.broadcast_as((n, 1))?.contiguous()?,
        ],
        1,
    )
}

/// The prototype cross-entropy of the paper: softmax over the scores, nll of the targets
/// (indices into the score columns, the last being U).
pub fn prototype_ce(scores: &Tensor, targets: &Tensor) -> Result<Tensor> {
    candle_nn::loss::nll(&candle_nn::ops::log_softmax(scores, D::Minus1)?, targets)
}

/// De Brabandere et al.'s discriminative loss on point embeddings grouped by instance
/// (`groups`: the row indices of each instance in `phi`): pull within δv of the instance mean,
/// push means 2δd apart, and a small pull of the means towards the origin.
pub fn discriminative(
    phi: &Tensor,
    groups: &[Vec<u32>],
    delta_v: f64,
    delta_d: f64,
    gamma: f64,
) -> Result<Tensor> {
    let dev = phi.device();
    let zero = Tensor::zeros((), phi.dtype(), dev)?;
    let groups: Vec<&Vec<u32>> = groups.iter().filter(|g| !g.is_empty()).collect();
    if groups.is_empty() {
        return Ok(zero);
    }
    let norm = |t: &Tensor| -> Result<Tensor> { (t.sqr()?.sum(D::Minus1)? + 1e-8)?.sqrt() };
    let mut means = Vec::with_capacity(groups.len());
    let mut pull = zero.clone();
    for g in &groups {
        let idx = Tensor::from_vec(g.to_vec(), g.len(), dev)?;
        let members = phi.index_select(&idx, 0)?;
        let mean = members.mean_keepdim(0)?;
        let dist = norm(&members.broadcast_sub(&mean)?)?;
        pull = (pull + (dist - delta_v)?.relu()?.sqr()?.mean_all()?)?;
        means.push(mean);
    }
    let c = groups.len();
    let pull = (pull / c as f64)?;
    let means = Tensor::cat(&means, 0)?; // (C, F)
    let push = if c > 1 {
        let mut total = zero.clone();
        for a in 0..c {
            for b in (a + 1)..c {
                let d = norm(&(means.get(a)? - means.get(b)?)?)?;
                total = (total + ((d.neg()? + 2.0 * delta_d)?.relu()?.sqr()?))?;
            }
        }
        (total / (c * (c - 1) / 2) as f64)?
    } else {
        zero.clone()
    };
    let reg = (norm(&means)?.mean_all()? * gamma)?;
    (pull + push)? + reg
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Compare the gradient of `f` at `x` with central finite differences, in f64.
    fn check(x: Vec<f64>, shape: &[usize], f: impl Fn(&Tensor) -> Result<Tensor>) {
        let dev = Device::Cpu;
        let v = Var::from_tensor(&Tensor::from_vec(x.clone(), shape, &dev).unwrap()).unwrap();
        let loss = f(v.as_tensor()).unwrap();
        let grads = loss.backward().unwrap();
        let g: Vec<f64> = grads
            .get(v.as_tensor())
            .expect("a gradient")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let eps = 1e-6;
        for i in 0..x.len() {
            let eval = |d: f64| {
                let mut y = x.clone();
                y[i] += d;
                f(&Tensor::from_vec(y, shape, &dev).unwrap())
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() <= 1e-5 * (1.0 + fd.abs()),
                "coordinate {i}: analytic {} vs numeric {fd}",
                g[i]
            );
        }
    }

    fn vals(n: usize, seed: u64, scale: f64) -> Vec<f64> {
        let mut r = osis::rng::SplitMix64::new(seed);
        (0..n).map(|_| scale * r.normal()).collect()
    }

    #[test]
    fn bce_is_finite_for_large_logits_and_matches_its_definition() {
        let x = Tensor::new(&[-60.0f64, -3.0, 0.0, 2.0, 60.0], &Device::Cpu).unwrap();
        let t = Tensor::new(&[0.0f64, 1.0, 1.0, 0.0, 1.0], &Device::Cpu).unwrap();
        let l: Vec<f64> = bce(&x, &t).unwrap().to_vec1().unwrap();
        let want = |x: f64, t: f64| {
            -(t * (1.0 / (1.0 + (-x).exp())).ln()
                + (1.0 - t) * (1.0 - 1.0 / (1.0 + (-x).exp())).ln())
        };
        for (i, (&xi, &ti)) in [-60.0f64, -3.0, 0.0, 2.0, 60.0]
            .iter()
            .zip(&[0.0, 1.0, 1.0, 0.0, 1.0])
            .enumerate()
        {
            assert!(l[i].is_finite());
            if xi.abs() < 30.0 {
                assert!((l[i] - want(xi, ti)).abs() < 1e-9);
            }
        }
        assert!(l[0] < 1e-20 && l[4] < 1e-20);
    }

    #[test]
    fn balanced_positives_weigh_each_class_run_alike() {
        let dev = Device::Cpu;
        let pos = Tensor::new(&[-2.0f64, 1.0, 1.0], &dev).unwrap();
        let neg = Tensor::new(&[-5.0f64], &dev).unwrap();
        let b = |x: f64| (1.0 + (-x).exp()).ln(); // BCE of a positive
        let n = (1.0 + (-5.0f64).exp()).ln(); // BCE of the negative
        let got = |g: &[usize]| {
            bce_ohnm(&pos, g, &neg, 1)
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
        };
        assert!((got(&[3]) - ((b(-2.0) + 2.0 * b(1.0)) / 3.0 + n)).abs() < 1e-12);
        assert!((got(&[1, 2]) - ((b(-2.0) + b(1.0)) / 2.0 + n)).abs() < 1e-12);
        assert!((got(&[1, 0, 2]) - got(&[1, 2])).abs() < 1e-15);
        assert!(bce_ohnm(&pos, &[2], &neg, 1).is_err());
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = Device::Cpu;
        // Classification with hard negatives: x holds 3 positives then 7 negatives.
        check(vals(10, 1, 2.0), &[10], |x| {
            bce_ohnm(&x.narrow(0, 0, 3)?, &[3], &x.narrow(0, 3, 7)?, 3)
        });
        // The same with the positives in two classes (1 and 2) and one empty one.
        check(vals(10, 1, 2.0), &[10], |x| {
            bce_ohnm(&x.narrow(0, 0, 3)?, &[1, 0, 2], &x.narrow(0, 3, 7)?, 3)
        });
        // IoU loss: predictions near their targets so that boxes overlap.
        let target =
            Tensor::new(&[[0.2f64, -0.1, 0.4, 1.2], [-0.3, 0.2, -0.2, 0.3]], &dev).unwrap();
        let yaw = Tensor::new(&[0.3f64, -1.1], &dev).unwrap();
        let p: Vec<f64> = target
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()
            .iter()
            .zip(vals(8, 2, 0.15))
            .map(|(a, b)| a + b)
            .collect();
        check(p, &[2, 4], |x| iou_loss(x, &target, &yaw));
        // Smooth L1 on both sides of its knee.
        let t2 = Tensor::new(&[0.0f64, 0.0, 0.0, 0.0], &dev).unwrap();
        check(vec![0.3, -0.6, 1.7, -2.4], &[4], |x| smooth_l1(x, &t2));
        // Prototype cross-entropy through eq. (1): gradient wrt φ, then wrt μ and log σ².
        let mu = Tensor::from_vec(vals(9, 3, 1.0), (3, 3), &dev).unwrap();
        let lv = Tensor::new(&[0.1f64, -0.3, 0.2], &dev).unwrap();
        let u = Tensor::new(&[-2.0f64], &dev).unwrap();
        let tg = Tensor::new(&[0u32, 2, 3, 1], &dev).unwrap();
        check(vals(12, 4, 1.0), &[4, 3], |phi| {
            prototype_ce(&association_scores(phi, &mu, &lv, &u)?, &tg)
        });
        let phi = Tensor::from_vec(vals(12, 5, 1.0), (4, 3), &dev).unwrap();
        check(vals(9, 6, 1.0), &[3, 3], |m| {
            prototype_ce(&association_scores(&phi, m, &lv, &u)?, &tg)
        });
        check(vec![0.1, -0.3, 0.2], &[3], |l| {
            prototype_ce(&association_scores(&phi, &mu, l, &u)?, &tg)
        });
        // Discriminative loss, with instances close enough that pull and push are active.
        let groups = vec![vec![0u32, 1, 2], vec![3, 4], vec![5]];
        check(vals(18, 7, 1.0), &[6, 3], |x| {
            discriminative(x, &groups, 0.5, 1.5, 0.001)
        });
    }

    #[test]
    fn association_scores_are_eq1() {
        let dev = Device::Cpu;
        let phi = Tensor::new(&[[1.0f64, 0.0]], &dev).unwrap();
        let mu = Tensor::new(&[[0.0f64, 0.0], [3.0, 0.0]], &dev).unwrap();
        let lv = Tensor::new(&[0.0f64, 2f64.ln()], &dev).unwrap();
        let u = Tensor::new(&[-1.0f64], &dev).unwrap();
        let s: Vec<Vec<f64>> = association_scores(&phi, &mu, &lv, &u)
            .unwrap()
            .to_vec2()
            .unwrap();
        assert!((s[0][0] + 0.5).abs() < 1e-12);
        assert!((s[0][1] + 1.0 + 2f64.ln()).abs() < 1e-12);
        assert_eq!(s[0][2], -1.0);
    }
}
