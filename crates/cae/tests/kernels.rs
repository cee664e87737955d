//! Every fast kernel against candle's stock ops, forward and gradients, on
//! random shapes.

use cae::ops::{self, Activation};
use candle_core::{DType, Device, Tensor, Var};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

fn rand_tensor(rng: &mut rand_chacha::ChaCha8Rng, dims: &[usize]) -> Tensor {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// Max |a - b| relative to max(1, max |b|).
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    a.iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()))
        / scale
}

fn act_strategy() -> impl Strategy<Value = Activation> {
    prop_oneof![
        Just(Activation::Identity),
        Just(Activation::Relu),
        Just(Activation::Sigmoid)
    ]
}

/// Forward outputs and the gradients of `sum(out * r)` for all inputs, with
/// the fast op and the stock op.
fn compare<F, S>(inputs: &[Tensor], seed: u64, fast: F, stock: S) -> Result<(), TestCaseError>
where
    F: Fn(&[Tensor]) -> candle_core::Result<Tensor>,
    S: Fn(&[Tensor]) -> candle_core::Result<Tensor>,
{
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = fast(&ts).unwrap();
    let ys = stock(&ts).unwrap();
    prop_assert_eq!(yf.dims(), ys.dims());
    let e = rel_err(&yf, &ys);
    prop_assert!(e < 2e-5, "forward differs: {}", e);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let r = rand_tensor(&mut rng, ys.dims());
    let gf = (yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gs = (ys * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        let a = gf.get(v).expect("fast gradient");
        let b = gs.get(v).expect("stock gradient");
        let e = rel_err(a, b);
        prop_assert!(e < 1e-4, "gradient of input {} differs: {}", i, e);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Square images: candle's stock conv2d backward picks one output
    /// padding from the height for both axes, so it fails on some
    /// non-square shapes (see `conv2d_non_square_finite_differences`).
    #[test]
    fn conv2d_matches_stock(
        b in 1usize..4, cin in 1usize..6, cout in 1usize..6,
        h in 1usize..11, k in 1usize..6, s in 1usize..4, p in 0usize..3,
        act in act_strategy(), seed in any::<u64>(),
    ) {
        let w = h;
        prop_assume!(h + 2 * p >= k);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = rand_tensor(&mut rng, &[b, cin, h, w]);
        let wt = rand_tensor(&mut rng, &[cout, cin, k, k]);
        let bias = rand_tensor(&mut rng, &[cout]);
        compare(
            &[x, wt, bias],
            seed ^ 1,
            |t| ops::conv2d(&t[0], &t[1], Some(&t[2]), s, p, act),
            |t| ops::conv2d_stock(&t[0], &t[1], Some(&t[2]), s, p, act),
        )?;
    }

    /// Non-square images: the forward pass against stock, the gradients of
    /// the (bilinear) loss `sum(conv2d(x, w) * r)` against central
    /// differences, which are exact for a loss linear in each argument.
    #[test]
    fn conv2d_non_square_finite_differences(
        b in 1usize..3, cin in 1usize..4, cout in 1usize..4,
        h in 1usize..9, w in 1usize..9, k in 1usize..5, s in 1usize..4, p in 0usize..3,
        seed in any::<u64>(),
    ) {
        prop_assume!(h + 2 * p >= k && w + 2 * p >= k);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = Var::from_tensor(&rand_tensor(&mut rng, &[b, cin, h, w])).unwrap();
        let wt = Var::from_tensor(&rand_tensor(&mut rng, &[cout, cin, k, k])).unwrap();
        let y = ops::conv2d(x.as_tensor(), wt.as_tensor(), None, s, p, Activation::Identity).unwrap();
        let stock = ops::conv2d_stock(x.as_tensor(), wt.as_tensor(), None, s, p, Activation::Identity).unwrap();
        prop_assert!(rel_err(&y, &stock) < 2e-5);
        let r = rand_tensor(&mut rng, y.dims());
        let grads = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let loss = |xx: &Tensor, ww: &Tensor| -> f64 {
            let y = xx.to_dtype(DType::F64).unwrap().conv2d(&ww.to_dtype(DType::F64).unwrap(), p, s, 1, 1).unwrap();
            (y * r.to_dtype(DType::F64).unwrap()).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
        };
        for (which, v) in [(0, &x), (1, &wt)] {
            let g = grads.get(v).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let base = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for i in 0..base.len().min(12) {
                let i = (i * 7919 + seed as usize % 13) % base.len();
                let at = |d: f32| {
                    let mut q = base.clone();
                    q[i] += d;
                    let t = Tensor::from_vec(q, v.dims(), &Device::Cpu).unwrap();
                    if which == 0 { loss(&t, wt.as_tensor()) } else { loss(x.as_tensor(), &t) }
                };
                let fd = (at(0.5) - at(-0.5)) as f32;
                prop_assert!((fd - g[i]).abs() < 1e-4 * fd.abs().max(1.0), "arg {} index {}: fd {} vs {}", which, i, fd, g[i]);
            }
        }
    }

    #[test]
    fn conv_transpose2d_matches_stock(
        b in 1usize..4, cin in 1usize..6, cout in 1usize..6,
        h in 1usize..9, w in 1usize..9, k in 1usize..6, s in 1usize..4, p in 0usize..3,
        act in act_strategy(), seed in any::<u64>(),
    ) {
        prop_assume!((h - 1) * s + k > 2 * p && (w - 1) * s + k > 2 * p);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = rand_tensor(&mut rng, &[b, cin, h, w]);
        let wt = rand_tensor(&mut rng, &[cin, cout, k, k]);
        let bias = rand_tensor(&mut rng, &[cout]);
        compare(
            &[x, wt, bias],
            seed ^ 2,
            |t| ops::conv_transpose2d(&t[0], &t[1], Some(&t[2]), s, p, 0, act),
            |t| ops::conv_transpose2d_stock(&t[0], &t[1], Some(&t[2]), s, p, 0, act),
        )?;
    }

    /// Enough channels for the shifted-GEMM formulation (`s^2 c >= 32`).
    #[test]
    fn many_channel_convolutions_match_stock(
        b in 1usize..3, c_small in 1usize..5, c_big in 8usize..20,
        h in 2usize..9, k in 1usize..6, s in 1usize..4, p in 0usize..3,
        act in act_strategy(), seed in any::<u64>(),
    ) {
        let c_big = if s == 1 { c_big * 2 } else { c_big };
        prop_assume!(h + 2 * p >= k && (h - 1) * s + k > 2 * p);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // conv2d with many input channels.
        let x = rand_tensor(&mut rng, &[b, c_big, h, h]);
        let wt = rand_tensor(&mut rng, &[c_small, c_big, k, k]);
        let bias = rand_tensor(&mut rng, &[c_small]);
        compare(
            &[x, wt, bias],
            seed ^ 5,
            |t| ops::conv2d(&t[0], &t[1], Some(&t[2]), s, p, act),
            |t| ops::conv2d_stock(&t[0], &t[1], Some(&t[2]), s, p, act),
        )?;
        // conv_transpose2d with many output channels.
        let x = rand_tensor(&mut rng, &[b, c_small, h, h]);
        let wt = rand_tensor(&mut rng, &[c_small, c_big, k, k]);
        let bias = rand_tensor(&mut rng, &[c_big]);
        compare(
            &[x, wt, bias],
            seed ^ 6,
            |t| ops::conv_transpose2d(&t[0], &t[1], Some(&t[2]), s, p, 0, act),
            |t| ops::conv_transpose2d_stock(&t[0], &t[1], Some(&t[2]), s, p, 0, act),
        )?;
    }

    #[test]
    fn linear_matches_stock(
        b in 1usize..9, fin in 1usize..40, fout in 1usize..40,
        act in act_strategy(), seed in any::<u64>(),
    ) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = rand_tensor(&mut rng, &[b, fin]);
        let wt = rand_tensor(&mut rng, &[fout, fin]);
        let bias = rand_tensor(&mut rng, &[fout]);
        compare(
            &[x, wt, bias],
            seed ^ 3,
            |t| ops::linear(&t[0], &t[1], Some(&t[2]), act),
            |t| ops::linear_stock(&t[0], &t[1], Some(&t[2]), act),
        )?;
    }

    #[test]
    fn batch_norm_matches_stock(
        n in 1usize..5, c in 1usize..6, h in 1usize..6, w in 1usize..6, relu in any::<bool>(),
        train in any::<bool>(), seed in any::<u64>(),
    ) {
        // With two values per channel the input gradient is exactly zero
        // (both normalised values are ±1), so both sides are pure rounding
        // noise scaled by a large 1/sigma; from four values on it is not.
        prop_assume!(n * h * w >= 4);
        let act = if relu { Activation::Relu } else { Activation::Identity };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = (rand_tensor(&mut rng, &[n, c, h, w]) * 3.0).unwrap();
        let gamma = (rand_tensor(&mut rng, &[c]) + 1.5).unwrap();
        let beta = rand_tensor(&mut rng, &[c]);
        let rm0 = rand_tensor(&mut rng, &[c]);
        let rv0 = (rand_tensor(&mut rng, &[c]) + 1.5).unwrap();
        let fast_rm = Var::from_tensor(&rm0.copy().unwrap()).unwrap();
        let fast_rv = Var::from_tensor(&rv0.copy().unwrap()).unwrap();
        let stock_rm = Var::from_tensor(&rm0.copy().unwrap()).unwrap();
        let stock_rv = Var::from_tensor(&rv0.copy().unwrap()).unwrap();
        let (frm, frv, srm, srv) = (fast_rm.clone(), fast_rv.clone(), stock_rm.clone(), stock_rv.clone());
        compare(
            &[x, gamma, beta],
            seed ^ 4,
            move |t| {
                use candle_core::ModuleT;
                cae::nn::BatchNorm2d::new(t[1].clone(), t[2].clone(), frm.clone(), frv.clone(), 1e-5, 0.1, act)
                    .forward_t(&t[0], train)
            },
            move |t| {
                use candle_core::ModuleT;
                let bn = candle_nn::BatchNorm::new_with_momentum(
                    c, srm.as_tensor().clone(), srv.as_tensor().clone(), t[1].clone(), t[2].clone(), 1e-5, 0.1,
                )?;
                act.apply_stock(&bn.forward_t(&t[0], train)?)
            },
        )?;
        prop_assert!(rel_err(fast_rm.as_tensor(), stock_rm.as_tensor()) < 1e-5);
        prop_assert!(rel_err(fast_rv.as_tensor(), stock_rv.as_tensor()) < 1e-5);
    }

    #[test]
    fn mse_matches_stock(n in 1usize..300, seed in any::<u64>()) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let a = rand_tensor(&mut rng, &[n]);
        let b = rand_tensor(&mut rng, &[n]);
        compare(
            &[a, b],
            seed,
            |t| ops::mse(&t[0], &t[1]),
            |t| candle_nn::loss::mse(&t[0], &t[1]),
        )?;
    }
}

/// The Table II layer shapes at a small batch, forward and backward.
#[test]
fn table_two_shapes_match_stock() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for &(cin, cout, h) in &[(3usize, 64usize, 112usize), (64, 32, 56), (32, 16, 28)] {
        let x = rand_tensor(&mut rng, &[2, cin, h, h]);
        let w = (rand_tensor(&mut rng, &[cout, cin, 4, 4]) * 0.1).unwrap();
        let b = rand_tensor(&mut rng, &[cout]);
        compare(
            &[x, w, b],
            1,
            |t| ops::conv2d(&t[0], &t[1], Some(&t[2]), 2, 1, Activation::Relu),
            |t| ops::conv2d_stock(&t[0], &t[1], Some(&t[2]), 2, 1, Activation::Relu),
        )
        .unwrap();
    }
    for &(cin, cout, h) in &[(16usize, 32usize, 14usize), (32, 64, 28), (64, 3, 56)] {
        let x = rand_tensor(&mut rng, &[2, cin, h, h]);
        let w = (rand_tensor(&mut rng, &[cin, cout, 4, 4]) * 0.1).unwrap();
        let b = rand_tensor(&mut rng, &[cout]);
        compare(
            &[x, w, b],
            2,
            |t| ops::conv_transpose2d(&t[0], &t[1], Some(&t[2]), 2, 1, 0, Activation::Sigmoid),
            |t| {
                ops::conv_transpose2d_stock(&t[0], &t[1], Some(&t[2]), 2, 1, 0, Activation::Sigmoid)
            },
        )
        .unwrap();
    }
}

/// Output padding (not covered by the stock comparison above, whose
/// backward does not support it): checked against finite differences.
#[test]
fn conv_transpose2d_output_padding_finite_differences() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let x = Var::from_tensor(&rand_tensor(&mut rng, &[2, 2, 3, 4])).unwrap();
    let w = Var::from_tensor(&rand_tensor(&mut rng, &[2, 3, 3, 3])).unwrap();
    let f = |x: &Tensor, w: &Tensor| {
        let y = ops::conv_transpose2d(x, w, None, 2, 1, 1, Activation::Identity).unwrap();
        assert_eq!(y.dims(), &[2, 3, 6, 8]);
        let stock = x.conv_transpose2d(w, 1, 1, 2, 1).unwrap();
        assert!(rel_err(&y, &stock) < 1e-5);
        y.sqr().unwrap().sum_all().unwrap()
    };
    let grads = f(x.as_tensor(), w.as_tensor()).backward().unwrap();
    for v in [&x, &w] {
        let g = grads
            .get(v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let base = v
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        for i in (0..base.len()).step_by(5) {
            let eval = |d: f32| {
                let mut p = base.clone();
                p[i] += d;
                let t = Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap();
                let (xx, ww) = if std::ptr::eq(v, &x) {
                    (t, w.as_tensor().clone())
                } else {
                    (x.as_tensor().clone(), t)
                };
                let y =
                    ops::conv_transpose2d(&xx, &ww, None, 2, 1, 1, Activation::Identity).unwrap();
                y.to_dtype(DType::F64)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            };
            let fd = (eval(1e-2) - eval(-1e-2)) / 2e-2;
            assert!(
                (fd - g[i] as f64).abs() < 2e-2 * fd.abs().max(1.0),
                "{i}: fd {fd} vs {}",
                g[i]
            );
        }
    }
}

/// Gradients only flow to tracked inputs; an untracked image gets none.
#[test]
fn untracked_input_gets_no_gradient() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let x = rand_tensor(&mut rng, &[2, 3, 8, 8]);
    let w = Var::from_tensor(&rand_tensor(&mut rng, &[4, 3, 4, 4])).unwrap();
    let y = ops::conv2d(&x, w.as_tensor(), None, 2, 1, Activation::Relu).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    assert!(g.get(w.as_tensor()).is_some());
}

#[test]
fn ops_reject_bad_inputs_without_panicking() {
    let x = Tensor::zeros((1, 3, 8, 8), DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::zeros((4, 2, 4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(ops::conv2d(&x, &w, None, 2, 1, Activation::Relu).is_err());
    let w = Tensor::zeros((4, 3, 12, 12), DType::F32, &Device::Cpu).unwrap();
    assert!(ops::conv2d(&x, &w, None, 2, 1, Activation::Relu).is_err());
    let w = Tensor::zeros((4, 3, 4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(ops::conv2d(&x, &w, None, 0, 1, Activation::Relu).is_err());
    let xi = Tensor::zeros((1, 3, 8, 8), DType::U8, &Device::Cpu).unwrap();
    assert!(ops::conv2d(&xi, &w, None, 2, 1, Activation::Relu).is_err());
    let wt = Tensor::zeros((3, 4, 4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(ops::conv_transpose2d(&x, &wt, None, 2, 1, 2, Activation::Relu).is_err());
    assert!(ops::linear(&x, &w, None, Activation::Relu).is_err());
    assert!(ops::mse(&x, &w).is_err());
}
