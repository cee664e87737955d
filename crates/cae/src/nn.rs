//! Layers with candle's `Module` / `ModuleT` interface, running either the
//! fast kernels of [`crate::ops`] or candle's stock ops ([`Kernels`]).

use candle_core::{Module, ModuleT, Result, Tensor, Var};
use serde::{Deserialize, Serialize};

use crate::ops::{self, Activation};

/// Which implementation a layer runs. Both compute the same function; the
/// stock path exists to check the fast one and to measure the difference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Kernels {
    /// This crate's im2col/col2im + GEMM custom ops with fused bias and
    /// activation.
    #[default]
    Fast,
    /// candle 0.11's stock ops (`conv2d`, `conv_transpose2d`,
    /// `candle_nn::Linear`, `candle_nn::BatchNorm`, ...).
    Stock,
}

/// A 2-D convolution layer: `act(conv2d(x, weight) + bias)`.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
    activation: Activation,
    kernels: Kernels,
}

impl Conv2d {
    /// A layer from a `[c_out, c_in, kh, kw]` weight and a `[c_out]` bias.
    pub fn new(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
        activation: Activation,
    ) -> Self {
        Conv2d {
            weight,
            bias,
            stride,
            padding,
            activation,
            kernels: Kernels::Fast,
        }
    }
    /// The same layer running `kernels`.
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }
    /// The weight, `[c_out, c_in, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The bias, `[c_out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let f = match self.kernels {
            Kernels::Fast => ops::conv2d,
            Kernels::Stock => ops::conv2d_stock,
        };
        f(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.stride,
            self.padding,
            self.activation,
        )
    }
}

/// A transposed 2-D convolution layer: `act(conv_transpose2d(x, weight) + bias)`.
#[derive(Clone, Debug)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    activation: Activation,
    kernels: Kernels,
}

impl ConvTranspose2d {
    /// A layer from a `[c_in, c_out, kh, kw]` weight and a `[c_out]` bias.
    pub fn new(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: usize,
        padding: usize,
        output_padding: usize,
        activation: Activation,
    ) -> Self {
        ConvTranspose2d {
            weight,
            bias,
            stride,
            padding,
            output_padding,
            activation,
            kernels: Kernels::Fast,
        }
    }
    /// The same layer running `kernels`.
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }
    /// The weight, `[c_in, c_out, kh, kw]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The bias, `[c_out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let f = match self.kernels {
            Kernels::Fast => ops::conv_transpose2d,
            Kernels::Stock => ops::conv_transpose2d_stock,
        };
        f(
            x,
            &self.weight,
            self.bias.as_ref(),
            self.stride,
            self.padding,
            self.output_padding,
            self.activation,
        )
    }
}

/// A fully connected layer: `act(x weight^T + bias)`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    activation: Activation,
    kernels: Kernels,
}

impl Linear {
    /// A layer from an `[out, in]` weight and an `[out]` bias.
    pub fn new(weight: Tensor, bias: Option<Tensor>, activation: Activation) -> Self {
        Linear {
            weight,
            bias,
            activation,
            kernels: Kernels::Fast,
        }
    }
    /// The same layer running `kernels`.
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }
    /// The weight, `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    /// The bias, `[out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self.kernels {
            Kernels::Fast => ops::linear(x, &self.weight, self.bias.as_ref(), self.activation),
            Kernels::Stock => {
                ops::linear_stock(x, &self.weight, self.bias.as_ref(), self.activation)
            }
        }
    }
}

/// Spatial batch normalisation over `[batch, channels, h, w]` with an
/// affine map and a fused activation.
///
/// `forward_t(x, true)` normalises with the batch statistics and updates the
/// running mean and variance (`running = (1 - momentum) * running + momentum
/// * batch`, the variance unbiased, as PyTorch and candle do);
/// `forward_t(x, false)` normalises with the running statistics.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    eps: f64,
    momentum: f64,
    activation: Activation,
    kernels: Kernels,
}

impl BatchNorm2d {
    /// A layer from `[c]` tensors: affine `weight` and `bias`, and the
    /// running statistics (updated in place in training mode).
    pub fn new(
        weight: Tensor,
        bias: Tensor,
        running_mean: Var,
        running_var: Var,
        eps: f64,
        momentum: f64,
        activation: Activation,
    ) -> Self {
        BatchNorm2d {
            weight,
            bias,
            running_mean,
            running_var,
            eps,
            momentum,
            activation,
            kernels: Kernels::Fast,
        }
    }
    /// The same layer running `kernels`.
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }
    /// The running mean, `[c]`.
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }
    /// The running (unbiased) variance, `[c]`.
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    fn update_running(&self, stats: &ops::BatchStats) -> Result<()> {
        let m = self.momentum as f32;
        let unbias = stats.count as f32 / (stats.count as f32 - 1.0);
        let rm = self.running_mean.as_tensor().to_vec1::<f32>()?;
        let rv = self.running_var.as_tensor().to_vec1::<f32>()?;
        let nm: Vec<f32> = rm
            .iter()
            .zip(&stats.mean)
            .map(|(r, b)| (1.0 - m) * r + m * b)
            .collect();
        let nv: Vec<f32> = rv
            .iter()
            .zip(&stats.var)
            .map(|(r, b)| (1.0 - m) * r + m * b * unbias)
            .collect();
        let dev = self.running_mean.device();
        self.running_mean
            .set(&Tensor::from_vec(nm, rm.len(), dev)?)?;
        self.running_var
            .set(&Tensor::from_vec(nv, rv.len(), dev)?)?;
        Ok(())
    }
}

impl ModuleT for BatchNorm2d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train {
            let per_channel = x.elem_count() / x.dim(1)?.max(1);
            if per_channel < 2 {
                candle_core::bail!(
                    "batch norm in training mode needs more than one value per channel, got input {:?}",
                    x.dims()
                )
            }
        }
        match (self.kernels, train) {
            (Kernels::Fast, true) => {
                let (y, stats) =
                    ops::batch_norm_train(x, &self.weight, &self.bias, self.eps, self.activation)?;
                self.update_running(&stats)?;
                Ok(y)
            }
            (Kernels::Fast, false) => {
                let mean = self.running_mean.as_tensor().to_vec1::<f32>()?;
                let var = self.running_var.as_tensor().to_vec1::<f32>()?;
                ops::batch_norm_eval(
                    x,
                    &self.weight,
                    &self.bias,
                    &mean,
                    &var,
                    self.eps,
                    self.activation,
                )
            }
            (Kernels::Stock, _) => {
                let bn = candle_nn::BatchNorm::new_with_momentum(
                    x.dim(1)?,
                    self.running_mean.as_tensor().clone(),
                    self.running_var.as_tensor().clone(),
                    self.weight.clone(),
                    self.bias.clone(),
                    self.eps,
                    self.momentum,
                )?;
                let y = bn.forward_t(x, train)?;
                self.activation.apply_stock(&y)
            }
        }
    }
}
