//! The model: architecture, fast against stock kernels end to end, batch
//! norm modes, weight files and the errors they raise.

use cae::{Cae, CaeConfig, Error, Frames, Kernels, ParamKind};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};

fn small(batch_norm: bool) -> CaeConfig {
    CaeConfig {
        height: 16,
        width: 24,
        conv_channels: vec![6, 5, 4],
        hidden: 12,
        features: 3,
        batch_norm,
        ..CaeConfig::default()
    }
}

fn images(n: usize, h: usize, w: usize, seed: u64) -> Tensor {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let v: Vec<f32> = (0..n * 3 * h * w)
        .map(|_| rng.random_range(0.0f32..1.0))
        .collect();
    Tensor::from_vec(v, (n, 3, h, w), &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    a.iter().zip(&b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

#[test]
fn table_two_architecture() {
    let c = CaeConfig::paper();
    assert_eq!((c.height, c.width, c.channels), (112, 112, 3));
    assert_eq!(c.conv_channels, vec![64, 32, 16]);
    assert_eq!((c.hidden, c.features), (1000, 10));
    assert!(c.batch_norm);
    assert_eq!(c.bottleneck(), (16, 14, 14));
    assert_eq!(c.flat_len(), 3136);
    assert_eq!(c.decoder_channels(), vec![16, 32, 64, 3]);
    let specs = c.param_specs();
    let shape = |n: &str| specs.iter().find(|s| s.name == n).map(|s| s.shape.clone());
    assert_eq!(shape("encoder.conv0.weight"), Some(vec![64, 3, 4, 4]));
    assert_eq!(shape("encoder.conv2.weight"), Some(vec![16, 32, 4, 4]));
    assert_eq!(shape("encoder.bn1.running_var"), Some(vec![32]));
    assert_eq!(shape("encoder.fc1.weight"), Some(vec![1000, 3136]));
    assert_eq!(shape("encoder.fc2.weight"), Some(vec![10, 1000]));
    assert_eq!(shape("decoder.fc1.weight"), Some(vec![1000, 10]));
    assert_eq!(shape("decoder.fc2.weight"), Some(vec![3136, 1000]));
    assert_eq!(shape("decoder.deconv0.weight"), Some(vec![16, 32, 4, 4]));
    assert_eq!(shape("decoder.deconv2.weight"), Some(vec![64, 3, 4, 4]));
    assert_eq!(shape("decoder.bn1.weight"), Some(vec![64]));
    assert_eq!(
        shape("decoder.bn2.weight"),
        None,
        "no batch norm before the output sigmoid"
    );
    // Convolutions 44_144, encoder batch norm 224, fully connected
    // 3_137_000 + 10_010 + 11_000 + 3_139_136, transposed convolutions
    // 44_131, decoder batch norm 192.
    assert_eq!(c.trainable_parameters(), 6_385_837);
    let no_bn = CaeConfig {
        batch_norm: false,
        ..c
    };
    assert!(no_bn
        .param_specs()
        .iter()
        .all(|s| s.kind != ParamKind::RunningMean));
}

#[test]
fn forward_shapes_and_ranges() {
    for bn in [false, true] {
        let cae = Cae::new(small(bn), 3).unwrap();
        let x = images(5, 16, 24, 1);
        let (z, y) = cae.forward_t(&x, true).unwrap();
        assert_eq!(z.dims(), &[5, 3]);
        assert_eq!(y.dims(), &[5, 3, 16, 24]);
        for t in [&z, &y] {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(
                v.iter().all(|&a| a > 0.0 && a < 1.0),
                "sigmoid outputs lie in (0, 1)"
            );
        }
        let z2 = cae.encode(&x).unwrap();
        assert_eq!(z2.dims(), &[5, 3]);
        assert_eq!(cae.decode(&z2).unwrap().dims(), &[5, 3, 16, 24]);
    }
}

/// The whole model with the fast kernels against the same model with
/// candle's stock ops: outputs, loss, every parameter gradient, and batch
/// norm running statistics.
#[test]
fn fast_model_matches_stock_model() {
    for bn in [false, true] {
        for train in [true, false] {
            let fast = Cae::new(small(bn), 11).unwrap();
            let mut stock = Cae::new(small(bn), 11).unwrap();
            stock.set_kernels(Kernels::Stock);
            let x = images(4, 16, 24, 2);
            let t = images(4, 16, 24, 3);
            let lf = fast.loss(&x, &t, train).unwrap();
            let ls = stock.loss(&x, &t, train).unwrap();
            let (lf_v, ls_v) = (
                lf.to_scalar::<f32>().unwrap(),
                ls.to_scalar::<f32>().unwrap(),
            );
            assert!(
                (lf_v - ls_v).abs() < 1e-5 * ls_v.abs().max(1.0),
                "loss {lf_v} vs {ls_v}"
            );
            let gf = lf.backward().unwrap();
            let gs = ls.backward().unwrap();
            for (pf, ps) in fast.params().iter().zip(stock.params()) {
                assert_eq!(pf.spec, ps.spec);
                if pf.spec.kind.trainable() {
                    let a = gf.get(&pf.var).expect("fast gradient");
                    let b = gs.get(&ps.var).expect("stock gradient");
                    let scale = b
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar::<f32>()
                        .unwrap()
                        .max(1e-3);
                    let d = max_diff(a, b) / scale;
                    assert!(
                        d < 2e-3,
                        "{} (bn {bn}, train {train}): gradient differs by {d}",
                        pf.spec.name
                    );
                } else {
                    let d = max_diff(pf.var.as_tensor(), ps.var.as_tensor());
                    assert!(
                        d < 1e-5,
                        "{}: running statistics differ by {d}",
                        pf.spec.name
                    );
                }
            }
        }
    }
}

/// The taped backward pass (`Cae::loss_and_grads` on the fast kernels)
/// gives candle's `backward()` gradients bit for bit, with batch norm and
/// without, and the stock kernels' `loss_and_grads` is candle's.
#[test]
fn taped_gradients_equal_candle_backward() {
    for bn in [false, true] {
        for kernels in [Kernels::Fast, Kernels::Stock] {
            let mut cae = Cae::new(small(bn), 5).unwrap();
            cae.set_kernels(kernels);
            let x = images(3, 16, 24, 8);
            let t = images(3, 16, 24, 9);
            let (lt, gt) = cae.loss_and_grads(&x, &t).unwrap();
            let lc = cae.loss(&x, &t, true).unwrap();
            assert_eq!(
                lt.to_scalar::<f32>().unwrap(),
                lc.to_scalar::<f32>().unwrap()
            );
            let gc = lc.backward().unwrap();
            let mut checked = 0;
            for p in cae.params().iter().filter(|p| p.spec.kind.trainable()) {
                let a = gt.get(&p.var).expect("taped gradient");
                let b = gc.get(&p.var).expect("candle gradient");
                let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                assert!(
                    a == b,
                    "{} (bn {bn}, {kernels:?}): taped and candle gradients differ",
                    p.spec.name
                );
                checked += 1;
            }
            assert!(checked >= 10, "{checked} parameters checked");
        }
    }
}

#[test]
fn batch_norm_modes() {
    let cae = Cae::new(small(true), 5).unwrap();
    let rm = |cae: &Cae| {
        cae.params()
            .iter()
            .find(|p| p.spec.name == "encoder.bn0.running_mean")
            .unwrap()
            .var
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap()
    };
    let before = rm(&cae);
    let x = images(6, 16, 24, 9);
    cae.encode(&x).unwrap();
    assert_eq!(
        rm(&cae),
        before,
        "evaluation mode leaves the running statistics alone"
    );
    cae.encode_t(&x, true).unwrap();
    assert_ne!(rm(&cae), before, "training mode updates them");
    // In evaluation mode a frame's features do not depend on its batch.
    let alone = cae.encode(&x.narrow(0, 0, 1).unwrap()).unwrap();
    let in_batch = cae.encode(&x).unwrap().narrow(0, 0, 1).unwrap();
    assert!(max_diff(&alone, &in_batch) < 1e-6);
    // In training mode it does (batch statistics).
    let alone = cae
        .encode_t(&x.narrow(0, 0, 2).unwrap(), true)
        .unwrap()
        .narrow(0, 0, 1)
        .unwrap();
    let in_batch = cae.encode_t(&x, true).unwrap().narrow(0, 0, 1).unwrap();
    assert!(max_diff(&alone, &in_batch) > 1e-7);
    // A single value per channel cannot be batch-normalised: an error, not a panic.
    let one = CaeConfig {
        height: 8,
        width: 8,
        conv_channels: vec![2, 2, 2],
        ..small(true)
    };
    let cae = Cae::new(one, 0).unwrap();
    assert!(cae.encode_t(&images(1, 8, 8, 0), true).is_err());
    assert!(cae.encode(&images(1, 8, 8, 0)).is_ok());
}

#[test]
fn seeded_initialisation() {
    let a = Cae::new(small(true), 7).unwrap();
    let b = Cae::new(small(true), 7).unwrap();
    let c = Cae::new(small(true), 8).unwrap();
    let x = images(2, 16, 24, 0);
    assert_eq!(
        max_diff(&a.encode(&x).unwrap(), &b.encode(&x).unwrap()),
        0.0
    );
    assert!(max_diff(&a.encode(&x).unwrap(), &c.encode(&x).unwrap()) > 0.0);
}

#[test]
fn input_errors_name_the_problem() {
    let cae = Cae::new(small(false), 0).unwrap();
    let px = vec![0u8; 2 * 16 * 16 * 3];
    let frames = Frames::new(&px, 16, 16, 3).unwrap();
    match cae.features(&frames, 8) {
        Err(Error::ImageSize {
            expected_height: 16,
            expected_width: 24,
            height: 16,
            width: 16,
        }) => {}
        other => panic!("expected ImageSize, got {other:?}"),
    }
    let px = vec![0u8; 2 * 16 * 24 * 4];
    let frames = Frames::new(&px, 16, 24, 4).unwrap();
    assert!(matches!(
        cae.features(&frames, 8),
        Err(Error::Channels {
            expected: 3,
            got: 4
        })
    ));
    let x = Tensor::zeros((2, 1, 16, 24), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(
        cae.encode(&x),
        Err(Error::Channels {
            expected: 3,
            got: 1
        })
    ));
    let x = Tensor::zeros((2, 3, 32, 24), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(cae.encode(&x), Err(Error::ImageSize { .. })));
    let x = Tensor::zeros((3, 16, 24), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(cae.encode(&x), Err(Error::BadInput(_))));
    let z = Tensor::zeros((2, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(cae.decode(&z), Err(Error::BadInput(_))));
    assert!(matches!(
        Frames::new(&[0u8; 10], 2, 2, 3),
        Err(Error::FrameBuffer { .. })
    ));
    let frames = Frames::new(&px, 16, 24, 4).unwrap();
    assert!(matches!(
        frames.to_tensor(&[5]),
        Err(Error::FrameIndex { index: 5, len: 2 })
    ));
    for bad in [
        CaeConfig {
            height: 20,
            ..small(false)
        },
        CaeConfig {
            conv_channels: vec![],
            ..small(false)
        },
        CaeConfig {
            features: 0,
            ..small(false)
        },
        CaeConfig {
            bn_momentum: 2.0,
            ..small(false)
        },
    ] {
        assert!(matches!(Cae::new(bad, 0), Err(Error::Config(_))));
    }
    assert!(Cae::new(
        CaeConfig {
            height: 20,
            conv_channels: vec![4, 4],
            ..small(false)
        },
        0
    )
    .is_ok());
}

#[test]
fn weights_round_trip_with_batch_norm_statistics() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cae.safetensors");
    let cae = Cae::new(small(true), 1).unwrap();
    let x = images(4, 16, 24, 4);
    cae.encode_t(&x, true).unwrap(); // move the running statistics off their initial values
    cae.save(&path).unwrap();
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "no temporary file left behind: {names:?}");
    let back = Cae::load(&path).unwrap();
    assert_eq!(back.config(), cae.config());
    for (a, b) in cae.params().iter().zip(back.params()) {
        assert_eq!(a.spec, b.spec);
        assert_eq!(
            a.var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            b.var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            "{} round-trips bit for bit",
            a.spec.name
        );
    }
    assert_eq!(
        max_diff(&cae.encode(&x).unwrap(), &back.encode(&x).unwrap()),
        0.0
    );
    // load_weights into a model of the same configuration.
    let mut other = Cae::new(small(true), 99).unwrap();
    other.load_weights(&path).unwrap();
    assert_eq!(
        max_diff(&cae.encode(&x).unwrap(), &other.encode(&x).unwrap()),
        0.0
    );
}

#[test]
fn file_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cae.safetensors");
    let cae = Cae::new(small(true), 1).unwrap();
    cae.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();

    // A model of another configuration.
    let mut wrong = Cae::new(
        CaeConfig {
            features: 4,
            ..small(true)
        },
        0,
    )
    .unwrap();
    match wrong.load_weights(&path) {
        Err(Error::CheckpointMismatch { reason, .. }) => {
            assert!(reason.contains("configuration"), "{reason}")
        }
        other => panic!("expected CheckpointMismatch, got {other:?}"),
    }

    // Truncated anywhere: in the length field, the header, or the data.
    for cut in [3, 20, bytes.len() / 2, bytes.len() - 1] {
        let p = dir.path().join(format!("cut{cut}.safetensors"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        match Cae::load(&p) {
            Err(Error::Truncated { expected, got, .. }) => {
                assert_eq!(got, cut as u64);
                assert!(expected > got);
            }
            other => panic!("cut at {cut}: expected Truncated, got {other:?}"),
        }
    }

    // Not a safetensors file at all.
    let p = dir.path().join("junk.safetensors");
    std::fs::write(&p, b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!").unwrap();
    assert!(matches!(Cae::load(&p), Err(Error::Corrupt { .. })));

    // A safetensors file from somewhere else.
    let p = dir.path().join("foreign.safetensors");
    let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("x".to_string(), t)]), &p)
        .unwrap();
    assert!(matches!(Cae::load(&p), Err(Error::Corrupt { .. })));

    // A missing file.
    assert!(matches!(
        Cae::load(dir.path().join("nope")),
        Err(Error::Io { .. })
    ));

    // Same configuration tag, but a tensor with the wrong shape.
    let p = dir.path().join("reshaped.safetensors");
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec(), v.data().to_vec()))
        .collect();
    for e in owned.iter_mut().filter(|e| e.0 == "encoder.fc2.bias") {
        e.1 = vec![1, e.1[0]];
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = owned
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), d)
                    .unwrap(),
            )
        })
        .collect();
    std::fs::write(
        &p,
        safetensors::serialize(views, meta.metadata().clone()).unwrap(),
    )
    .unwrap();
    match Cae::load(&p) {
        Err(Error::CheckpointMismatch { reason, .. }) => {
            assert!(reason.contains("encoder.fc2.bias"), "{reason}")
        }
        other => panic!("expected CheckpointMismatch, got {other:?}"),
    }
}

#[test]
fn frames_in_several_buffers_are_the_frames_of_one() {
    // The same 7 frames in one buffer and in three (2, 0 and 5 frames):
    // every accessor, the tensors, the features and the reconstruction loss
    // agree, whole and in ranges across the buffers' seams.
    let (h, w) = (16, 24);
    let fl = h * w * 3;
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let px: Vec<u8> = (0..7 * fl).map(|_| rng.random()).collect();
    let one = Frames::new(&px, h, w, 3).unwrap();
    let parts = [&px[..2 * fl], &px[2 * fl..2 * fl], &px[2 * fl..]];
    let many = Frames::from_parts(&parts, h, w, 3).unwrap();
    assert_eq!((many.len(), many.frame_len()), (7, fl));
    assert_eq!(one.data(), Some(&px[..]));
    assert_eq!(many.data(), None, "three buffers are not one");
    assert_eq!(many.runs(), vec![&px[..2 * fl], &px[2 * fl..]]);
    for i in 0..8 {
        assert_eq!(many.frame(i), one.frame(i), "frame {i}");
    }
    let idx = [6, 0, 2, 1, 5];
    let t = |f: &Frames<'_>| {
        f.to_tensor(&idx)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(t(&many), t(&one));
    for (a, b) in [(0, 7), (1, 3), (2, 7), (3, 5), (2, 2)] {
        let (ro, rm) = (one.range(a, b).unwrap(), many.range(a, b).unwrap());
        assert_eq!(rm.len(), b - a);
        for i in 0..b - a {
            assert_eq!(rm.frame(i), ro.frame(i), "range {a}..{b} frame {i}");
        }
        let joined: Vec<u8> = rm.runs().concat();
        assert_eq!(joined, ro.data().unwrap(), "range {a}..{b}");
    }
    assert_eq!(
        many.range(3, 5).unwrap().data(),
        Some(&px[3 * fl..5 * fl]),
        "within one part"
    );
    assert!(matches!(
        many.range(2, 8),
        Err(Error::FrameIndex { index: 8, len: 7 })
    ));
    let cae = Cae::new(small(true), 3).unwrap();
    let (fo, fm) = (
        cae.features(&one, 4).unwrap(),
        cae.features(&many, 4).unwrap(),
    );
    assert_eq!(fo.len(), fm.len());
    let worst = fo
        .iter()
        .zip(&fm)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-6, "features differ by {worst}");
    let mse = |f: &Frames<'_>| cae.reconstruction_mse(f, Some(&[6, 1, 3]), 2).unwrap();
    assert_eq!(mse(&many), mse(&one));
    let bad = [&px[..fl], &px[..fl - 1]];
    assert!(matches!(
        Frames::from_parts(&bad, h, w, 3),
        Err(Error::FrameBuffer { .. })
    ));
}

#[test]
fn the_validation_loss_through_the_frame_encoder_matches_the_batched_one() {
    // From `FRAME_ENCODER_MIN` frames on, the fast kernels take the
    // features from the frame encoder and decode in batches: the loss is
    // the batched path's (the stock model's here) to float precision, over
    // indices in any order across the buffers of a view.
    let (h, w) = (16, 24);
    let fl = h * w * 3;
    let n = 45;
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let px: Vec<u8> = (0..n * fl).map(|_| rng.random()).collect();
    let parts = [&px[..13 * fl], &px[13 * fl..]];
    let frames = Frames::from_parts(&parts, h, w, 3).unwrap();
    let fast = Cae::new(small(true), 7).unwrap();
    let mut stock = Cae::new(small(true), 7).unwrap();
    stock.set_kernels(Kernels::Stock);
    let idx: Vec<usize> = (0..n).rev().filter(|i| i % 9 != 4).collect();
    assert!(idx.len() >= cae::model::FRAME_ENCODER_MIN);
    for batch in [4, 16, 64] {
        let a = fast.reconstruction_mse(&frames, Some(&idx), batch).unwrap();
        let b = stock
            .reconstruction_mse(&frames, Some(&idx), batch)
            .unwrap();
        assert!((a - b).abs() < 1e-5 * b, "batch {batch}: {a} vs {b}");
    }
    let all = fast.reconstruction_mse(&frames, None, 16).unwrap();
    let every: Vec<usize> = (0..n).collect();
    assert_eq!(
        all,
        fast.reconstruction_mse(&frames, Some(&every), 16).unwrap()
    );
    let mut bad = idx.clone();
    bad[7] = n;
    assert!(matches!(
        fast.reconstruction_mse(&frames, Some(&bad), 16),
        Err(Error::FrameIndex { index, len }) if index == n && len == n
    ));
}

#[test]
fn the_mean_frame_loss_is_the_frames_variance_about_their_mean() {
    let (n, h, w) = (7, 3, 4);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let data: Vec<u8> = (0..n * h * w * 3).map(|_| rng.random()).collect();
    let (a, b) = data.split_at(3 * h * w * 3);
    let parts = [a, b];
    let frames = Frames::from_parts(&parts, h, w, 3).unwrap();
    let naive = |idx: &[usize]| {
        let len = h * w * 3;
        let mut total = 0f64;
        for v in 0..len {
            let xs: Vec<f64> = idx
                .iter()
                .map(|&i| f64::from(data[i * len + v]) / 255.0)
                .collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            total += xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        }
        total / len as f64
    };
    let all: Vec<usize> = (0..n).collect();
    let got = frames.mean_frame_mse(None).unwrap();
    assert!(
        (got - naive(&all)).abs() < 1e-12,
        "{got} against {}",
        naive(&all)
    );
    let some = [1, 4, 6];
    let got = frames.mean_frame_mse(Some(&some)).unwrap();
    assert!((got - naive(&some)).abs() < 1e-12);
    // One frame is its own mean.
    assert_eq!(frames.mean_frame_mse(Some(&[2])).unwrap(), 0.0);
    assert!(matches!(
        frames.mean_frame_mse(Some(&[7])),
        Err(Error::FrameIndex { index: 7, len: 7 })
    ));
    assert!(matches!(
        frames.mean_frame_mse(Some(&[])),
        Err(Error::Empty(_))
    ));
}
