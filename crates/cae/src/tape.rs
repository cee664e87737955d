//! Reverse-mode differentiation of this crate's ops without candle's
//! zero-filled gradient buffers.
//!
//! candle's `Tensor::backward` starts every tensor's gradient as a tensor
//! of zeros and adds each contribution into it (`zeros_like`, then `add`):
//! for the CAE, a chain in which every activation feeds exactly one op,
//! that is a zero fill on one thread and one more pass over every
//! activation, for nothing (about a sixth of a Table II training step on
//! the development machine). A [`Tape`] records the ops of [`crate::ops`]
//! applied on this thread inside [`Tape::record`] and runs their own
//! backward passes (the same `bwd` code that `backward()` calls) in reverse
//! order, keeping each gradient as it comes and adding only where a tensor
//! feeds several ops. The gradients equal `backward()`'s bit for bit (a
//! zero may come out as `-0.0` where candle's `0 + g` gives `+0.0`).
//!
//! Only this crate's ops and [`crate::ops::reshape`] are recorded. A
//! gradient that reaches a tensor made by any other op is an error of
//! [`Tape::backward`], never a silently missing gradient.
//!
//! ```
//! use candle_core::{Device, Tensor, Var};
//! use cae::ops::{linear, mse, Activation};
//! use cae::tape::Tape;
//!
//! let w = Var::from_tensor(&Tensor::ones((2, 3), candle_core::DType::F32, &Device::Cpu)?)?;
//! let x = Tensor::ones((4, 3), candle_core::DType::F32, &Device::Cpu)?;
//! let target = Tensor::zeros((4, 2), candle_core::DType::F32, &Device::Cpu)?;
//! let (loss, tape) = Tape::record(|| mse(&linear(&x, &w, None, Activation::Identity)?, &target))?;
//! let grads = tape.backward(&loss)?;
//! let g = grads.get(w.as_tensor()).expect("a gradient for w");
//! assert_eq!(g.to_vec2::<f32>()?, loss.backward()?.get(w.as_tensor()).unwrap().to_vec2::<f32>()?);
//! # Ok::<(), candle_core::Error>(())
//! ```

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::Arc;

use candle_core::backprop::GradStore;
use candle_core::{bail, CustomOp2, CustomOp3, Result, Tensor, TensorId};

/// A recorded op: its backward pass and its inputs.
enum Recorded {
    Op2(Arc<Box<dyn CustomOp2 + Send + Sync>>, [Tensor; 2]),
    Op3(Arc<Box<dyn CustomOp3 + Send + Sync>>, [Tensor; 3]),
    /// A reshape (or a contiguous copy): the gradient takes the input's
    /// shape.
    Reshape(Tensor),
}

struct Entry {
    op: Recorded,
    out: Tensor,
}

thread_local! {
    /// The tape being recorded on this thread, if any.
    static RECORDING: RefCell<Option<Vec<Entry>>> = const { RefCell::new(None) };
}

/// The ops of this crate applied inside one [`Tape::record`], in order.
pub struct Tape {
    entries: Vec<Entry>,
}

impl std::fmt::Debug for Tape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tape")
            .field("ops", &self.entries.len())
            .finish()
    }
}

/// Puts the outer recording (if any) back when `record` ends, also when
/// its closure panics.
struct Restore(Option<Vec<Entry>>);

impl Drop for Restore {
    fn drop(&mut self) {
        let outer = self.0.take();
        RECORDING.with(|r| *r.borrow_mut() = outer);
    }
}

impl Tape {
    /// Runs `f`, recording every op of this crate it applies on this
    /// thread; returns `f`'s value and the tape. A `record` inside `f`
    /// records its own ops only (they are not on the outer tape).
    ///
    /// # Errors
    /// `f`'s error (the tape is dropped).
    pub fn record<T, E>(
        f: impl FnOnce() -> std::result::Result<T, E>,
    ) -> std::result::Result<(T, Tape), E> {
        let restore = Restore(RECORDING.with(|r| r.borrow_mut().replace(Vec::new())));
        let value = f();
        let entries = RECORDING
            .with(|r| r.borrow_mut().take())
            .unwrap_or_default();
        drop(restore);
        Ok((value?, Tape { entries }))
    }

    /// Ops recorded.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether no op was recorded.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The gradients of the scalar `loss` with respect to every variable
    /// the recorded ops reached, as `loss.backward()` would give them.
    ///
    /// # Errors
    /// A failing backward pass, or a gradient that reached a tensor made
    /// by an op the tape did not record (an op outside this crate between
    /// recorded ones): the variables before it would get no gradient.
    pub fn backward(self, loss: &Tensor) -> Result<GradStore> {
        // Each pending gradient with the tensor it belongs to.
        let mut grads: HashMap<TensorId, (Tensor, Tensor)> = HashMap::new();
        grads.insert(loss.id(), (loss.clone(), loss.ones_like()?.contiguous()?));
        for entry in self.entries.into_iter().rev() {
            let Some((_, grad)) = grads.remove(&entry.out.id()) else {
                continue;
            };
            let out = &entry.out;
            match entry.op {
                Recorded::Op2(op, [a, b]) => {
                    let (ga, gb) = op.bwd(&a, &b, out, &grad)?;
                    accumulate(&mut grads, a, ga)?;
                    accumulate(&mut grads, b, gb)?;
                }
                Recorded::Op3(op, [a, b, c]) => {
                    let (ga, gb, gc) = op.bwd(&a, &b, &c, out, &grad)?;
                    accumulate(&mut grads, a, ga)?;
                    accumulate(&mut grads, b, gb)?;
                    accumulate(&mut grads, c, gc)?;
                }
                Recorded::Reshape(x) => {
                    let g = grad.reshape(x.dims())?;
                    accumulate(&mut grads, x, Some(g))?;
                }
            }
        }
        let mut store = GradStore::default();
        for (id, (t, g)) in grads {
            if !t.is_variable() && t.track_op() {
                bail!(
                    "cae tape: a gradient reached a tensor of shape {:?} made by an op the tape did \
                     not record (only this crate's ops and ops::reshape are recorded)",
                    t.dims()
                )
            }
            store.insert_id(id, g);
        }
        Ok(store)
    }
}

/// Adds `g` to `t`'s pending gradient (or makes it the gradient).
fn accumulate(
    grads: &mut HashMap<TensorId, (Tensor, Tensor)>,
    t: Tensor,
    g: Option<Tensor>,
) -> Result<()> {
    let Some(g) = g else { return Ok(()) };
    match grads.get_mut(&t.id()) {
        Some((_, sum)) => *sum = sum.add(&g)?,
        None => {
            grads.insert(t.id(), (t, g));
        }
    }
    Ok(())
}

/// Whether a tape is recording on this thread.
fn recording() -> bool {
    RECORDING.with(|r| r.borrow().is_some())
}

fn push(entry: Entry) {
    RECORDING.with(|r| {
        if let Some(tape) = r.borrow_mut().as_mut() {
            tape.push(entry);
        }
    });
}

/// Applies a ternary op of this crate, recording it when a tape records.
pub(crate) fn apply3<C: CustomOp3 + Send + Sync + 'static>(
    x: &Tensor,
    a: &Tensor,
    b: &Tensor,
    op: C,
) -> Result<Tensor> {
    let op: Arc<Box<dyn CustomOp3 + Send + Sync>> = Arc::new(Box::new(op));
    let out = x.apply_op3_arc(a, b, op.clone())?;
    if recording() {
        push(Entry {
            op: Recorded::Op3(op, [x.clone(), a.clone(), b.clone()]),
            out: out.clone(),
        });
    }
    Ok(out)
}

/// Applies a binary op of this crate, recording it when a tape records.
pub(crate) fn apply2<C: CustomOp2 + Send + Sync + 'static>(
    x: &Tensor,
    a: &Tensor,
    op: C,
) -> Result<Tensor> {
    let op: Arc<Box<dyn CustomOp2 + Send + Sync>> = Arc::new(Box::new(op));
    let out = x.apply_op2_arc(a, op.clone())?;
    if recording() {
        push(Entry {
            op: Recorded::Op2(op, [x.clone(), a.clone()]),
            out: out.clone(),
        });
    }
    Ok(out)
}

/// Records `out = reshape(x)` (or a contiguous copy of `x`) when a tape
/// records and the two are different tensors.
pub(crate) fn record_reshape(x: &Tensor, out: &Tensor) {
    if x.id() != out.id() && recording() {
        push(Entry {
            op: Recorded::Reshape(x.clone()),
            out: out.clone(),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{linear, mse, reshape, Activation};
    use candle_core::{DType, Device, Var};

    fn ramp(shape: &[usize], scale: f32) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * scale)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn values(g: &GradStore, v: &Var) -> Vec<f32> {
        g.get(v.as_tensor())
            .expect("a gradient")
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    /// A weight used by two ops sums both contributions and reshapes pass
    /// gradients through, as in candle; a non-contiguous input (copied by
    /// the op) is fine.
    #[test]
    fn shared_weight_reshape_and_copy_match_candle() {
        let w = Var::from_tensor(&ramp(&[4, 4], 0.1)).unwrap();
        let b = Var::from_tensor(&ramp(&[4], 0.05)).unwrap();
        let x = ramp(&[4, 4], 0.2);
        let target = ramp(&[4, 4], 0.01);
        let f = || -> Result<Tensor> {
            let h = linear(&x.t()?, &w, Some(&b), Activation::Relu)?;
            let h = reshape(&h, (2, 8))?;
            let h = reshape(&h, (4, 4))?;
            let h = linear(&h, &w, None, Activation::Sigmoid)?;
            mse(&h, &target)
        };
        let (loss, tape) = Tape::record(f).unwrap();
        assert!(tape.len() >= 5, "{tape:?}");
        let taped = tape.backward(&loss).unwrap();
        let candle = f().unwrap().backward().unwrap();
        assert_eq!(values(&taped, &w), values(&candle, &w));
        assert_eq!(values(&taped, &b), values(&candle, &b));
        assert!(values(&taped, &w).iter().any(|&v| v != 0.0));
    }

    /// An op outside the crate between recorded ones is an error, not a
    /// missing gradient.
    #[test]
    fn an_unrecorded_op_is_an_error() {
        let w = Var::from_tensor(&ramp(&[2, 3], 0.1)).unwrap();
        let x = ramp(&[4, 3], 0.2);
        let target = Tensor::zeros((4, 2), DType::F32, &Device::Cpu).unwrap();
        let (loss, tape) = Tape::record(|| {
            let h = linear(&x, &w, None, Activation::Identity)?;
            mse(&(h * 2.0)?, &target)
        })
        .unwrap();
        let err = tape.backward(&loss).unwrap_err().to_string();
        assert!(err.contains("did not record"), "{err}");
    }

    /// Nothing is recorded outside `record`; an inner `record` keeps its
    /// ops off the outer tape, and the outer one records again after it.
    #[test]
    fn recording_is_scoped() {
        let w = Var::from_tensor(&ramp(&[2, 3], 0.1)).unwrap();
        let x = ramp(&[4, 3], 0.2);
        let lin = || linear(&x, &w, None, Activation::Identity);
        lin().unwrap();
        assert!(!recording());
        let ((_, inner), outer) = Tape::record(|| -> Result<_> {
            lin()?;
            let inner = Tape::record(lin)?;
            lin()?;
            Ok(inner)
        })
        .unwrap();
        assert_eq!((outer.len(), inner.len()), (2, 1));
        assert!(!recording());
        let failed: Result<((), Tape)> = Tape::record(|| {
            lin()?;
            bail!("stop")
        });
        assert!(failed.is_err());
        assert!(!recording());
    }
}
