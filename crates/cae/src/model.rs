//! The convolutional autoencoder of Table II: configuration, parameters,
//! forward passes, feature extraction and weight files.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Module, ModuleT, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::encoder;
use crate::error::{Error, Result};
use crate::frames::{self, Frames};
use crate::io;
use crate::nn::{BatchNorm2d, Conv2d, ConvTranspose2d, Kernels, Linear};
use crate::ops::{self, Activation};

/// Kernel size, stride and padding of every (transposed) convolution: each
/// halves (doubles) the image.
pub const KERNEL: usize = 4;
/// Stride of every (transposed) convolution.
pub const STRIDE: usize = 2;
/// Padding of every (transposed) convolution.
pub const PADDING: usize = 1;

/// From this many frames on, [`Cae::features`] (fast kernels) runs the
/// [`crate::FrameEncoder`] kernels (conv stacks frame by frame, the fully
/// connected layers per 64 frames) instead of batches through candle.
/// Preparing their plan (10 to 20 ms for Table II) costs about as much as
/// encoding 10 frames the batched way; below this the batched path is kept.
pub const FRAME_ENCODER_MIN: usize = 32;

/// File format tag of weight files.
pub const MODEL_FORMAT: &str = "cae.model";
/// Version of the weight file layout.
pub const FORMAT_VERSION: &str = "1";

/// The architecture. The defaults are Table II of the paper: 112 x 112 RGB
/// input, convolutions 3 -> 64 -> 32 -> 16 (kernel 4, stride 2, padding 1;
/// 112 -> 56 -> 28 -> 14), each followed by batch norm and ReLU, fully
/// connected 3136 -> 1000 -> 10 with sigmoid features; the decoder mirrors
/// it (10 -> 1000 -> 3136, transposed convolutions 16 -> 32 -> 64 -> 3, a
/// sigmoid on the image).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CaeConfig {
    /// Image height; a multiple of `2^conv_channels.len()` (8 by default).
    pub height: usize,
    /// Image width; a multiple of `2^conv_channels.len()`.
    pub width: usize,
    /// Colour channels of the images (3 for RGB).
    pub channels: usize,
    /// Output channels of the encoder's convolutions, in order; the decoder
    /// runs them backwards down to `channels`.
    pub conv_channels: Vec<usize>,
    /// Width of the hidden fully connected layer on both sides.
    pub hidden: usize,
    /// Number of image features (the bottleneck), each in (0, 1).
    pub features: usize,
    /// Batch norm after every convolution but the decoder's last.
    pub batch_norm: bool,
    /// Batch-norm epsilon.
    pub bn_eps: f64,
    /// Batch-norm running-average momentum.
    pub bn_momentum: f64,
}

impl Default for CaeConfig {
    fn default() -> Self {
        CaeConfig {
            height: 112,
            width: 112,
            channels: 3,
            conv_channels: vec![64, 32, 16],
            hidden: 1000,
            features: 10,
            batch_norm: true,
            bn_eps: 1e-5,
            bn_momentum: 0.1,
        }
    }
}

/// What a parameter tensor is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ParamKind {
    /// A convolution or fully connected weight (trained).
    Weight,
    /// A bias (trained).
    Bias,
    /// A batch-norm scale (trained).
    BnWeight,
    /// A batch-norm shift (trained).
    BnBias,
    /// A batch-norm running mean (updated in training mode, not by the optimiser).
    RunningMean,
    /// A batch-norm running variance (updated in training mode, not by the optimiser).
    RunningVar,
}

impl ParamKind {
    /// True for the tensors the optimiser updates.
    pub fn trainable(self) -> bool {
        !matches!(self, ParamKind::RunningMean | ParamKind::RunningVar)
    }
}

/// One named parameter tensor as it appears in weight files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamSpec {
    /// Tensor name, e.g. `encoder.conv0.weight`.
    pub name: String,
    /// Tensor shape.
    pub shape: Vec<usize>,
    /// What it is.
    pub kind: ParamKind,
}

impl CaeConfig {
    /// Table II (the default).
    pub fn paper() -> Self {
        Self::default()
    }

    /// Checks that the configuration can be built.
    pub fn validate(&self) -> Result<()> {
        let l = self.conv_channels.len();
        if l == 0 || l > 8 {
            return Err(Error::Config(format!(
                "conv_channels must list 1 to 8 layers, got {}",
                l
            )));
        }
        let m = 1usize << l;
        if self.height == 0
            || self.width == 0
            || !self.height.is_multiple_of(m)
            || !self.width.is_multiple_of(m)
        {
            return Err(Error::Config(format!(
                "image size {}x{} must be a positive multiple of {m} for {l} stride-2 layers",
                self.height, self.width
            )));
        }
        if self.channels == 0
            || self.conv_channels.contains(&0)
            || self.hidden == 0
            || self.features == 0
        {
            return Err(Error::Config(format!(
                "channel counts, hidden width and feature count must be positive: {self:?}"
            )));
        }
        let bn_ok =
            self.bn_eps > 0.0 && self.bn_eps.is_finite() && (0.0..=1.0).contains(&self.bn_momentum);
        if !bn_ok {
            return Err(Error::Config(format!(
                "batch-norm eps must be positive and momentum in [0, 1]: eps {}, momentum {}",
                self.bn_eps, self.bn_momentum
            )));
        }
        Ok(())
    }

    /// Shape `(channels, height, width)` of the last encoder convolution's
    /// output (16 x 14 x 14 for Table II).
    pub fn bottleneck(&self) -> (usize, usize, usize) {
        let l = self.conv_channels.len();
        let c = self.conv_channels.last().copied().unwrap_or(0);
        (c, self.height >> l, self.width >> l)
    }

    /// Length of the flattened bottleneck (3136 for Table II).
    pub fn flat_len(&self) -> usize {
        let (c, h, w) = self.bottleneck();
        c * h * w
    }

    /// Every parameter tensor, in file order: names, shapes and kinds.
    pub fn param_specs(&self) -> Vec<ParamSpec> {
        let mut out = Vec::new();
        let mut push =
            |name: String, shape: Vec<usize>, kind| out.push(ParamSpec { name, shape, kind });
        let k = KERNEL;
        let mut cin = self.channels;
        for (i, &c) in self.conv_channels.iter().enumerate() {
            push(
                format!("encoder.conv{i}.weight"),
                vec![c, cin, k, k],
                ParamKind::Weight,
            );
            push(format!("encoder.conv{i}.bias"), vec![c], ParamKind::Bias);
            if self.batch_norm {
                bn_specs(&mut push, format!("encoder.bn{i}"), c);
            }
            cin = c;
        }
        let (f, h, z) = (self.flat_len(), self.hidden, self.features);
        push("encoder.fc1.weight".into(), vec![h, f], ParamKind::Weight);
        push("encoder.fc1.bias".into(), vec![h], ParamKind::Bias);
        push("encoder.fc2.weight".into(), vec![z, h], ParamKind::Weight);
        push("encoder.fc2.bias".into(), vec![z], ParamKind::Bias);
        push("decoder.fc1.weight".into(), vec![h, z], ParamKind::Weight);
        push("decoder.fc1.bias".into(), vec![h], ParamKind::Bias);
        push("decoder.fc2.weight".into(), vec![f, h], ParamKind::Weight);
        push("decoder.fc2.bias".into(), vec![f], ParamKind::Bias);
        let chans = self.decoder_channels();
        for (i, pair) in chans.windows(2).enumerate() {
            let (ci, co) = (pair[0], pair[1]);
            push(
                format!("decoder.deconv{i}.weight"),
                vec![ci, co, k, k],
                ParamKind::Weight,
            );
            push(format!("decoder.deconv{i}.bias"), vec![co], ParamKind::Bias);
            if self.batch_norm && i + 2 < chans.len() {
                bn_specs(&mut push, format!("decoder.bn{i}"), co);
            }
        }
        out
    }

    /// Channels through the decoder's transposed convolutions, e.g.
    /// `[16, 32, 64, 3]`.
    pub fn decoder_channels(&self) -> Vec<usize> {
        let mut c: Vec<usize> = self.conv_channels.iter().rev().copied().collect();
        c.push(self.channels);
        c
    }

    /// Total number of trainable scalars.
    pub fn trainable_parameters(&self) -> usize {
        self.param_specs()
            .iter()
            .filter(|p| p.kind.trainable())
            .map(|p| p.shape.iter().product::<usize>())
            .sum()
    }
}

fn bn_specs(push: &mut impl FnMut(String, Vec<usize>, ParamKind), prefix: String, c: usize) {
    push(format!("{prefix}.weight"), vec![c], ParamKind::BnWeight);
    push(format!("{prefix}.bias"), vec![c], ParamKind::BnBias);
    push(
        format!("{prefix}.running_mean"),
        vec![c],
        ParamKind::RunningMean,
    );
    push(
        format!("{prefix}.running_var"),
        vec![c],
        ParamKind::RunningVar,
    );
}

/// A parameter tensor of a [`Cae`].
#[derive(Clone, Debug)]
pub struct Param {
    /// Name, shape and kind.
    pub spec: ParamSpec,
    /// The variable (shared with the layers that use it).
    pub var: Var,
}

#[derive(Clone, Debug)]
struct Block<L> {
    layer: L,
    bn: Option<BatchNorm2d>,
}

/// The parameters by name, for building the layers around them.
struct Lookup<'a> {
    by_name: HashMap<&'a str, &'a Var>,
    config: &'a CaeConfig,
}

impl Lookup<'_> {
    fn var(&self, name: &str) -> Result<Var> {
        self.by_name
            .get(name)
            .map(|v| (*v).clone())
            .ok_or_else(|| Error::Config(format!("internal: no parameter {name}")))
    }

    fn tensor(&self, name: &str) -> Result<Tensor> {
        Ok(self.var(name)?.as_tensor().clone())
    }

    /// The batch norm `prefix` (and its ReLU) when `on`, else none.
    fn batch_norm(&self, on: bool, prefix: &str) -> Result<Option<BatchNorm2d>> {
        if !on {
            return Ok(None);
        }
        Ok(Some(BatchNorm2d::new(
            self.tensor(&format!("{prefix}.weight"))?,
            self.tensor(&format!("{prefix}.bias"))?,
            self.var(&format!("{prefix}.running_mean"))?,
            self.var(&format!("{prefix}.running_var"))?,
            self.config.bn_eps,
            self.config.bn_momentum,
            Activation::Relu,
        )))
    }

    fn linear(&self, prefix: &str, act: Activation) -> Result<Linear> {
        Ok(Linear::new(
            self.tensor(&format!("{prefix}.weight"))?,
            Some(self.tensor(&format!("{prefix}.bias"))?),
            act,
        ))
    }

    /// The encoder's convolutions, each followed by batch norm (and its
    /// ReLU) when the model has it, else by a ReLU of its own.
    fn encoder(&self) -> Result<Vec<Block<Conv2d>>> {
        let with_bn = self.config.batch_norm;
        (0..self.config.conv_channels.len())
            .map(|i| {
                let act = if with_bn {
                    Activation::Identity
                } else {
                    Activation::Relu
                };
                let layer = Conv2d::new(
                    self.tensor(&format!("encoder.conv{i}.weight"))?,
                    Some(self.tensor(&format!("encoder.conv{i}.bias"))?),
                    STRIDE,
                    PADDING,
                    act,
                );
                let bn = self.batch_norm(with_bn, &format!("encoder.bn{i}"))?;
                Ok(Block { layer, bn })
            })
            .collect()
    }

    /// The decoder's transposed convolutions: batch norm after each but
    /// the last when the model has it; the last ends in a sigmoid.
    fn decoder(&self) -> Result<Vec<Block<ConvTranspose2d>>> {
        let n = self.config.conv_channels.len();
        (0..n)
            .map(|i| {
                let last = i + 1 == n;
                let with_bn = self.config.batch_norm && !last;
                let act = if last {
                    Activation::Sigmoid
                } else if with_bn {
                    Activation::Identity
                } else {
                    Activation::Relu
                };
                let layer = ConvTranspose2d::new(
                    self.tensor(&format!("decoder.deconv{i}.weight"))?,
                    Some(self.tensor(&format!("decoder.deconv{i}.bias"))?),
                    STRIDE,
                    PADDING,
                    0,
                    act,
                );
                let bn = self.batch_norm(with_bn, &format!("decoder.bn{i}"))?;
                Ok(Block { layer, bn })
            })
            .collect()
    }
}

/// The convolutional autoencoder.
///
/// ```
/// use cae::{Cae, CaeConfig, Frames};
///
/// // A small model: 16 x 16 RGB frames, 4 features.
/// let config = CaeConfig {
///     height: 16,
///     width: 16,
///     conv_channels: vec![8, 4],
///     hidden: 32,
///     features: 4,
///     ..CaeConfig::default()
/// };
/// let cae = Cae::new(config, 1)?;
/// let pixels = vec![128u8; 5 * 16 * 16 * 3];
/// let frames = Frames::new(&pixels, 16, 16, 3)?;
/// let features = cae.features(&frames, 64)?; // 5 x 4 values in (0, 1)
/// assert_eq!(features.len(), 5 * 4);
/// assert!(features.iter().all(|&f| f > 0.0 && f < 1.0));
/// # Ok::<(), cae::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct Cae {
    config: CaeConfig,
    params: Vec<Param>,
    encoder: Vec<Block<Conv2d>>,
    enc_fc: [Linear; 2],
    dec_fc: [Linear; 2],
    decoder: Vec<Block<ConvTranspose2d>>,
    kernels: Kernels,
}

impl Cae {
    /// A freshly initialised model, with PyTorch's default initialisation
    /// drawn from a ChaCha8 RNG seeded with `seed`: every weight and bias
    /// uniform in `±1 / sqrt(fan_in)`, where `fan_in` is the weight's second
    /// dimension times the kernel area (for transposed convolutions too, as
    /// PyTorch computes it); batch norm scale 1, shift 0, running mean 0,
    /// running variance 1.
    pub fn new(config: CaeConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut values = Vec::new();
        let mut bound = 1.0f32;
        for spec in config.param_specs() {
            let n: usize = spec.shape.iter().product();
            let v = match spec.kind {
                ParamKind::Weight => {
                    let fan_in: usize = spec.shape[1..].iter().product();
                    bound = (1.0 / (fan_in.max(1) as f64).sqrt()) as f32;
                    (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
                }
                ParamKind::Bias => (0..n).map(|_| rng.random_range(-bound..=bound)).collect(),
                ParamKind::BnBias | ParamKind::RunningMean => vec![0.0; n],
                ParamKind::BnWeight | ParamKind::RunningVar => vec![1.0; n],
            };
            values.push(v);
        }
        Self::from_values(config, values)
    }

    /// Builds the layers around parameter values given in `param_specs` order.
    fn from_values(config: CaeConfig, values: Vec<Vec<f32>>) -> Result<Self> {
        let specs = config.param_specs();
        let mut params = Vec::with_capacity(specs.len());
        for (spec, v) in specs.into_iter().zip(values) {
            let var = Var::from_tensor(&io::tensor(v, &spec.shape)?)?;
            params.push(Param { spec, var });
        }
        let lookup = Lookup {
            by_name: params
                .iter()
                .map(|p| (p.spec.name.as_str(), &p.var))
                .collect(),
            config: &config,
        };
        let encoder = lookup.encoder()?;
        let enc_fc = [
            lookup.linear("encoder.fc1", Activation::Relu)?,
            lookup.linear("encoder.fc2", Activation::Sigmoid)?,
        ];
        let dec_fc = [
            lookup.linear("decoder.fc1", Activation::Relu)?,
            lookup.linear("decoder.fc2", Activation::Relu)?,
        ];
        let decoder = lookup.decoder()?;
        drop(lookup);
        Ok(Cae {
            config,
            params,
            encoder,
            enc_fc,
            dec_fc,
            decoder,
            kernels: Kernels::Fast,
        })
    }

    /// The architecture.
    pub fn config(&self) -> &CaeConfig {
        &self.config
    }

    /// The kernels the layers run.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Switches every layer to `kernels` (the parameters are shared, so a
    /// model can be evaluated both ways).
    pub fn set_kernels(&mut self, kernels: Kernels) {
        self.kernels = kernels;
        for b in &mut self.encoder {
            b.layer = b.layer.clone().with_kernels(kernels);
            b.bn = b.bn.take().map(|bn| bn.with_kernels(kernels));
        }
        for b in &mut self.decoder {
            b.layer = b.layer.clone().with_kernels(kernels);
            b.bn = b.bn.take().map(|bn| bn.with_kernels(kernels));
        }
        for l in self.enc_fc.iter_mut().chain(self.dec_fc.iter_mut()) {
            *l = l.clone().with_kernels(kernels);
        }
    }

    /// All parameters, in file order.
    pub fn params(&self) -> &[Param] {
        &self.params
    }

    /// The variables the optimiser updates (everything but batch-norm
    /// running statistics), in file order.
    pub fn trainable_vars(&self) -> Vec<Var> {
        self.params
            .iter()
            .filter(|p| p.spec.kind.trainable())
            .map(|p| p.var.clone())
            .collect()
    }

    /// Checks that `frames` fit the model.
    pub fn check_frames(&self, frames: &Frames<'_>) -> Result<()> {
        self.check_geometry(frames.channels(), frames.height(), frames.width())
    }

    fn check_geometry(&self, c: usize, h: usize, w: usize) -> Result<()> {
        if c != self.config.channels {
            return Err(Error::Channels {
                expected: self.config.channels,
                got: c,
            });
        }
        if h != self.config.height || w != self.config.width {
            return Err(Error::ImageSize {
                expected_height: self.config.height,
                expected_width: self.config.width,
                height: h,
                width: w,
            });
        }
        Ok(())
    }

    fn check_images(&self, x: &Tensor) -> Result<()> {
        if x.dtype() != candle_core::DType::F32 {
            return Err(Error::BadInput(format!(
                "images must be f32, got {:?}",
                x.dtype()
            )));
        }
        match *x.dims() {
            [_, c, h, w] => self.check_geometry(c, h, w),
            ref d => Err(Error::BadInput(format!(
                "images must be [batch, channels, height, width], got shape {d:?}"
            ))),
        }
    }

    /// Image features `[batch, features]` in (0, 1) of `[batch, channels,
    /// height, width]` images with values in `[0, 1]`. `train` selects
    /// batch-norm training mode (batch statistics, running averages updated).
    pub fn encode_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.check_images(x)?;
        let mut h = x.clone();
        for b in &self.encoder {
            h = b.layer.forward(&h)?;
            if let Some(bn) = &b.bn {
                h = bn.forward_t(&h, train)?;
            }
        }
        let n = h.dim(0)?;
        let h = ops::reshape(&h, (n, ()))?;
        let h = self.enc_fc[0].forward(&h)?;
        Ok(self.enc_fc[1].forward(&h)?)
    }

    /// [`Cae::encode_t`] in evaluation mode.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        self.encode_t(x, false)
    }

    /// Reconstructed images `[batch, channels, height, width]` in (0, 1) from
    /// features `[batch, features]`.
    pub fn decode_t(&self, z: &Tensor, train: bool) -> Result<Tensor> {
        match *z.dims() {
            [_, f] if f == self.config.features => {}
            ref d => {
                return Err(Error::BadInput(format!(
                    "features must be [batch, {}], got shape {d:?}",
                    self.config.features
                )))
            }
        }
        let h = self.dec_fc[0].forward(z)?;
        let h = self.dec_fc[1].forward(&h)?;
        let (c, hh, ww) = self.config.bottleneck();
        let mut h = ops::reshape(&h, (z.dim(0)?, c, hh, ww))?;
        for b in &self.decoder {
            h = b.layer.forward(&h)?;
            if let Some(bn) = &b.bn {
                h = bn.forward_t(&h, train)?;
            }
        }
        Ok(h)
    }

    /// [`Cae::decode_t`] in evaluation mode.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        self.decode_t(z, false)
    }

    /// Features and reconstruction of `x`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let z = self.encode_t(x, train)?;
        let y = self.decode_t(&z, train)?;
        Ok((z, y))
    }

    /// The training loss: mean squared error between the reconstruction of
    /// `input` and `target`, a scalar tensor.
    pub fn loss(&self, input: &Tensor, target: &Tensor, train: bool) -> Result<Tensor> {
        let (_, y) = self.forward_t(input, train)?;
        if y.dims() != target.dims() {
            return Err(Error::BadInput(format!(
                "target shape {:?} differs from the reconstruction {:?}",
                target.dims(),
                y.dims()
            )));
        }
        Ok(match self.kernels {
            Kernels::Fast => ops::mse(&y, target)?,
            Kernels::Stock => candle_nn::loss::mse(&y, target)?,
        })
    }

    /// The training loss ([`Cae::loss`] in training mode) and its gradients
    /// with respect to the parameters, for one optimiser step. With the
    /// fast kernels the backward pass runs on a [`crate::tape::Tape`] (the
    /// ops' own backward passes without candle's zero-filled gradient
    /// buffers: the same gradients, in less time); with the stock ops it is
    /// candle's `backward()`.
    ///
    /// # Errors
    /// Wrong input shapes, or a failing kernel.
    pub fn loss_and_grads(
        &self,
        input: &Tensor,
        target: &Tensor,
    ) -> Result<(Tensor, candle_core::backprop::GradStore)> {
        match self.kernels {
            Kernels::Fast => {
                let (loss, tape) = crate::tape::Tape::record(|| self.loss(input, target, true))?;
                let grads = tape.backward(&loss)?;
                Ok((loss, grads))
            }
            Kernels::Stock => {
                let loss = self.loss(input, target, true)?;
                let grads = loss.backward()?;
                Ok((loss, grads))
            }
        }
    }

    /// Features of every frame, `[frames.len() * features]` row-major,
    /// computed in evaluation mode (pixels / 255, batch norm with the
    /// running statistics).
    ///
    /// With the fast kernels and at least [`FRAME_ENCODER_MIN`] frames, a
    /// [`crate::FrameEncoder`] plan is prepared once, the conv stacks run
    /// frame by frame on rayon's threads (faster than batched convolutions
    /// here) and the fully connected layers on chunks of 64 frames (`batch`
    /// is then unused). Otherwise the frames go through [`Cae::encode`] in
    /// batches of `batch`. Both agree to about 1e-6.
    pub fn features(&self, frames: &Frames<'_>, batch: usize) -> Result<Vec<f32>> {
        self.check_frames(frames)?;
        if self.kernels == Kernels::Fast && frames.len() >= FRAME_ENCODER_MIN {
            return encoder::features(self, frames);
        }
        let batch = batch.max(1);
        let mut out = Vec::with_capacity(frames.len() * self.config.features);
        let mut start = 0;
        while start < frames.len() {
            let end = (start + batch).min(frames.len());
            let idx: Vec<usize> = (start..end).collect();
            let z = self.encode(&frames.to_tensor(&idx)?)?;
            out.extend(z.flatten_all()?.to_vec1::<f32>()?);
            start = end;
        }
        Ok(out)
    }

    /// Reconstructions of the frames at `indices`, as `u8` frames in the
    /// same `[k, height, width, channels]` layout.
    pub fn reconstruct(&self, frames: &Frames<'_>, indices: &[usize]) -> Result<Vec<u8>> {
        self.check_frames(frames)?;
        let (_, y) = self.forward_t(&frames.to_tensor(indices)?, false)?;
        frames::to_bytes(&y)
    }

    /// Mean squared reconstruction error per value (pixels in `[0, 1]`) over
    /// the frames at `indices` (all frames when `None`), in evaluation mode
    /// with clean inputs, `batch` frames at a time.
    ///
    /// With the fast kernels and at least [`FRAME_ENCODER_MIN`] frames the
    /// features come from the [`crate::FrameEncoder`] kernels, as in
    /// [`Cae::features`] (they agree with the batched encoder to about
    /// 1e-6), and only the decoder runs in batches: the CAE trainer's
    /// per-epoch validation costs about a quarter less.
    pub fn reconstruction_mse(
        &self,
        frames: &Frames<'_>,
        indices: Option<&[usize]>,
        batch: usize,
    ) -> Result<f64> {
        self.check_frames(frames)?;
        let all: Vec<usize>;
        let idx = match indices {
            Some(i) => i,
            None => {
                all = (0..frames.len()).collect();
                &all
            }
        };
        if idx.is_empty() {
            return Err(Error::Empty("no frames to evaluate".into()));
        }
        let (batch, d) = (batch.max(1), self.config.features);
        // The frame encoder's features, when it runs (else the batched
        // encoder's, chunk by chunk below).
        let z = if self.kernels == Kernels::Fast && idx.len() >= FRAME_ENCODER_MIN {
            Some(encoder::features_of(self, frames, Some(idx))?)
        } else {
            None
        };
        let mut total = 0f64;
        for (c, chunk) in idx.chunks(batch).enumerate() {
            let x = frames.to_tensor(chunk)?;
            let y = match &z {
                Some(z) => {
                    let zc = &z[c * batch * d..(c * batch + chunk.len()) * d];
                    self.decode(&Tensor::from_slice(
                        zc,
                        (chunk.len(), d),
                        &candle_core::Device::Cpu,
                    )?)?
                }
                None => self.forward_t(&x, false)?.1,
            };
            let l = ops::mse(&y, &x)?.to_scalar::<f32>()? as f64;
            total += l * chunk.len() as f64;
        }
        Ok(total / idx.len() as f64)
    }

    /// Copies of every parameter's current values, in file order.
    pub fn snapshot(&self) -> Result<Vec<Tensor>> {
        Ok(self
            .params
            .iter()
            .map(|p| p.var.as_tensor().copy())
            .collect::<candle_core::Result<_>>()?)
    }

    /// Restores values taken by [`Cae::snapshot`].
    pub fn restore(&self, snapshot: &[Tensor]) -> Result<()> {
        if snapshot.len() != self.params.len() {
            return Err(Error::BadInput(format!(
                "snapshot of {} tensors for a model of {}",
                snapshot.len(),
                self.params.len()
            )));
        }
        for (p, t) in self.params.iter().zip(snapshot) {
            if t.dims() != p.spec.shape.as_slice() {
                return Err(Error::BadInput(format!(
                    "snapshot tensor for {} has shape {:?}, expected {:?}",
                    p.spec.name,
                    t.dims(),
                    p.spec.shape
                )));
            }
            p.var.set(t)?;
        }
        Ok(())
    }

    pub(crate) fn entries(&self, prefix: &str) -> Result<Vec<io::Entry>> {
        self.params
            .iter()
            .map(|p| {
                Ok(io::Entry {
                    name: format!("{prefix}{}", p.spec.name),
                    shape: p.spec.shape.clone(),
                    bytes: io::tensor_bytes(p.var.as_tensor())?,
                })
            })
            .collect()
    }

    pub(crate) fn metadata(&self, format: &str) -> Result<HashMap<String, String>> {
        let mut m = HashMap::new();
        m.insert("format".into(), format.into());
        m.insert("version".into(), FORMAT_VERSION.into());
        m.insert(
            "config".into(),
            serde_json::to_string(&self.config).map_err(|e| Error::Config(e.to_string()))?,
        );
        Ok(m)
    }

    /// Writes the weights (batch-norm statistics included) as safetensors,
    /// atomically. Tensor names and shapes are [`CaeConfig::param_specs`];
    /// metadata `format = "cae.model"`, `version`, `config` (JSON).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = io::serialize(path, &self.entries("")?, self.metadata(MODEL_FORMAT)?)?;
        io::write_atomic(path, &bytes)
    }

    /// Loads a model written by [`Cae::save`] (its configuration comes from
    /// the file). A file that ends early is [`Error::Truncated`]; a damaged
    /// or foreign one, or one holding a NaN or an infinity, is
    /// [`Error::Corrupt`] naming the file (and the tensor).
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = io::read(path)?;
        let st = io::parse(path, &bytes)?;
        check_format(path, &st, MODEL_FORMAT)?;
        let config = read_config(path, &st)?;
        config.validate().map_err(|e| Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("stored configuration is invalid: {e}"),
        })?;
        let values = read_values(path, &st, &config, "", true)?;
        Self::from_values(config, values)
    }

    /// Loads weights written by [`Cae::save`] into this model, which must
    /// have the same configuration ([`Error::CheckpointMismatch`] otherwise);
    /// damaged files and non-finite values are errors as for [`Cae::load`],
    /// and leave the model as it was.
    pub fn load_weights(&mut self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = io::read(path)?;
        let st = io::parse(path, &bytes)?;
        check_format(path, &st, MODEL_FORMAT)?;
        self.load_from(path, &st, "", true)
    }

    /// Sets parameters from tensors named `{prefix}{name}` in `st`, after
    /// checking the stored configuration.
    pub(crate) fn load_from(
        &self,
        path: &Path,
        st: &io::Parsed<'_>,
        prefix: &str,
        exact: bool,
    ) -> Result<()> {
        let config = read_config(path, st)?;
        if config != self.config {
            return Err(Error::CheckpointMismatch {
                path: path.to_path_buf(),
                reason: format!(
                    "it was written for configuration {config:?}, this model has {:?}",
                    self.config
                ),
            });
        }
        let values = read_values(path, st, &self.config, prefix, exact)?;
        for (p, v) in self.params.iter().zip(values) {
            p.var.set(&io::tensor(v, &p.spec.shape)?)?;
        }
        Ok(())
    }
}

pub(crate) fn check_format(path: &Path, st: &io::Parsed<'_>, format: &str) -> Result<()> {
    let got = io::meta(path, st, "format")?;
    if got != format {
        return Err(Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("format tag is `{got}`, expected `{format}`"),
        });
    }
    let v = io::meta(path, st, "version")?;
    if v != FORMAT_VERSION {
        return Err(Error::Corrupt {
            path: path.to_path_buf(),
            reason: format!("format version `{v}` is not supported (expected `{FORMAT_VERSION}`)"),
        });
    }
    Ok(())
}

pub(crate) fn read_config(path: &Path, st: &io::Parsed<'_>) -> Result<CaeConfig> {
    serde_json::from_str(io::meta(path, st, "config")?).map_err(|e| Error::Corrupt {
        path: path.to_path_buf(),
        reason: format!("bad configuration JSON: {e}"),
    })
}

/// Reads every parameter `{prefix}{name}`, checking shapes; with `exact`,
/// tensors the model does not have are an error too.
fn read_values(
    path: &Path,
    st: &io::Parsed<'_>,
    config: &CaeConfig,
    prefix: &str,
    exact: bool,
) -> Result<Vec<Vec<f32>>> {
    let mismatch = |reason: String| Error::CheckpointMismatch {
        path: path.to_path_buf(),
        reason,
    };
    let specs = config.param_specs();
    if exact {
        let known: std::collections::HashSet<String> = specs
            .iter()
            .map(|s| format!("{prefix}{}", s.name))
            .collect();
        let mut extra: Vec<String> = st
            .names()
            .into_iter()
            .filter(|n| !known.contains(*n))
            .map(str::to_string)
            .collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return Err(mismatch(format!(
                "unexpected tensor `{name}` ({} extra)",
                extra.len()
            )));
        }
    }
    specs
        .iter()
        .map(|s| {
            let name = format!("{prefix}{}", s.name);
            let view = st
                .tensor(&name)
                .map_err(|_| mismatch(format!("tensor `{name}` is missing")))?;
            if view.shape() != s.shape.as_slice() {
                return Err(mismatch(format!(
                    "tensor `{name}` has shape {:?}, the model needs {:?}",
                    view.shape(),
                    s.shape
                )));
            }
            io::f32s(path, &name, &view)
        })
        .collect()
}
