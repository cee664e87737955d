//! [`FrameEncoder`]: a prepared, allocation-free encoder for one frame at a
//! time (the camera loop of the controller), outside candle.
//!
//! Layout: activations are kept channels-last (`[y, x, c]`), each conv
//! input with a zero border of the convolution's padding, so every window
//! row `(kj, ci)` of a kernel row `ki` is one contiguous run of
//! `KERNEL * c` floats. A convolution is then a direct kernel: a tile of
//! output positions times a group of 16-channel output vectors, the
//! accumulators held in registers, the input values broadcast, the weights
//! (eval-mode batch norm folded in, prepacked `[group][ki][kj][ci][lanes]`)
//! streamed once per tile. Bias and ReLU are applied as the tile is stored,
//! straight into the next layer's zero-bordered input.
//!
//! The first fully connected layer (3136 -> 1000, 12.5 MB of weights, a
//! memory-bound matrix-vector product) is stored transposed, one
//! contiguous row per input, with its inputs permuted from the `[c, h, w]`
//! flattening to the channels-last order of the last conv output; only the
//! rows of nonzero inputs are read (the inputs are a ReLU output, about
//! half zeros), which halves its memory traffic. The second one (1000 ->
//! 10) is packed in blocks of 16 outputs (`[block][input][16]`).
//!
//! Kernels: AVX-512F intrinsics, AVX2 + FMA intrinsics of the same
//! structure on 8-lane registers (a tile of 6 positions x one 16-channel
//! vector, 12 accumulators), or plain loops for the build's target: the
//! level of [`crate::isa`] when the encoder is prepared (the highest the
//! CPU has unless `MOTION_SWITCHING_ISA` or [`crate::set_isa`] says
//! otherwise, never one it lacks). How far they agree is stated on
//! [`Isa`]: `Avx2` and `Avx512` within 1e-5 of `Portable` on the features.
//!
//! Threads: see [`FrameEncoder`]; the sharing protocol is documented on
//! [`Shared`], the choice on [`Chooser`].

use std::collections::HashMap;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::frames::Frames;
use crate::kernels::{gemm_par, isa, matmul, sigmoid, Isa, Strides};
use crate::model::{Cae, KERNEL, PADDING, STRIDE};

/// Lanes of an output vector (one AVX-512 register of `f32`).
const LANES: usize = 16;

/// A `f32` buffer whose first element is 64-byte aligned (a cache line and
/// an AVX-512 register).
struct Aligned {
    buf: Vec<f32>,
    off: usize,
    len: usize,
}

impl std::fmt::Debug for Aligned {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Aligned({} floats)", self.len)
    }
}

impl Aligned {
    fn zeros(len: usize) -> Aligned {
        let buf = vec![0f32; len + LANES];
        let off = buf.as_ptr().align_offset(64).min(LANES);
        Aligned { buf, off, len }
    }
    fn as_slice(&self) -> &[f32] {
        &self.buf[self.off..self.off + self.len]
    }
    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

/// Output channels `c0 .. c0 + 16 * nv` of a convolution, whose packed
/// weights start at `woff`.
#[derive(Clone, Copy, Debug)]
struct Group {
    c0: usize,
    nv: usize,
    woff: usize,
}

/// One convolution (+ folded batch norm + ReLU) on channels-last buffers.
#[derive(Debug)]
struct ConvLayer {
    /// Pixels per row of the (zero-bordered) input buffer.
    in_row: usize,
    /// Channel stride of the input buffer.
    cs: usize,
    /// Floats per kernel row: `KERNEL * cs`.
    run: usize,
    /// Output size.
    oh: usize,
    ow: usize,
    /// Output channels rounded up to whole vectors (the output's channel stride).
    cpad: usize,
    /// Zero border around the output (the next conv's padding; 0 for the last).
    out_border: usize,
    groups: Vec<Group>,
    /// `[group][ki][kj][ci < cs][16 * nv]`, zero for padding channels.
    weights: Aligned,
    /// `[cpad]`, zero for padding channels.
    bias: Vec<f32>,
}

impl ConvLayer {
    fn in_len(&self) -> usize {
        // Rows needed: STRIDE * (oh - 1) + KERNEL, with the border.
        (STRIDE * (self.oh - 1) + KERNEL) * self.in_row * self.cs
    }
    fn out_row(&self) -> usize {
        self.ow + 2 * self.out_border
    }
    fn out_len(&self) -> usize {
        (self.oh + 2 * self.out_border) * self.out_row() * self.cpad
    }
    fn positions(&self) -> usize {
        self.oh * self.ow
    }
    /// Input offset of output position `p`'s window.
    #[inline]
    fn in_offset(&self, p: usize) -> usize {
        let (oy, ox) = (p / self.ow, p % self.ow);
        (STRIDE * oy * self.in_row + STRIDE * ox) * self.cs
    }
    /// Output offset of position `p`.
    #[inline]
    fn out_offset(&self, p: usize) -> usize {
        let (oy, ox) = (p / self.ow, p % self.ow);
        ((oy + self.out_border) * self.out_row() + ox + self.out_border) * self.cpad
    }
}

/// A fully connected layer `y = act(W x + b)` (fc2) with `W` packed in
/// blocks of 16 outputs: `[block][input][16]`.
#[derive(Debug)]
struct Dense {
    n_in: usize,
    /// Outputs rounded up to whole blocks.
    n_out_pad: usize,
    weights: Aligned,
    bias: Vec<f32>,
}

impl Dense {
    fn blocks(&self) -> usize {
        self.n_out_pad / LANES
    }
}

/// The first fully connected layer `y = relu(W x + b)`, computed over the
/// nonzero inputs only (the ReLU output of the last conv, about half zeros),
/// with `W` stored transposed, `[input][n_out_pad]`: each nonzero input
/// reads one contiguous row, each zero input skips it.
#[derive(Debug)]
struct Sparse {
    n_in: usize,
    /// Outputs rounded up to whole vectors.
    n_out_pad: usize,
    weights: Aligned,
    bias: Vec<f32>,
}

impl Sparse {
    fn vectors(&self) -> usize {
        self.n_out_pad / LANES
    }
}

/// A part of the encoder that two threads can share: a convolution or the
/// first fully connected layer, cut into `chunks` pieces of `chunk` output
/// positions (conv) or 16-output vectors (fc1).
#[derive(Clone, Copy, Debug)]
struct Stage {
    kind: StageKind,
    chunk: usize,
    chunks: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum StageKind {
    Conv(usize),
    Fc1,
}

/// Tile widths of the AVX-512 conv kernels: 6, 12 and 14 positions (for 4,
/// 2 and 1 output vectors); conv chunks are multiples of all three.
const TILE_LCM: usize = 84;
/// Chunks a shared stage is cut into (about; small enough that a helper
/// thread that starts late still takes a share).
const CHUNKS: usize = 16;
/// Multiply-adds from which a convolution is shared between two threads.
const SHARE_CONV_MACS: usize = 4_000_000;
/// Weights from which the first fully connected layer is shared.
const SHARE_FC_WEIGHTS: usize = 1_000_000;
/// How long the helper thread spins for the next shared stage before it
/// parks.
const HELPER_SPIN: std::time::Duration = std::time::Duration::from_micros(50);

/// Which layers two threads share.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Sharing {
    /// None (no helper thread).
    Off,
    /// The large ones (the default on two or more threads).
    Large,
    /// Every convolution and fc1, however small (for tests).
    #[cfg(test)]
    All,
}

/// The immutable part: geometry, packed weights, stages. Shared by the
/// encoders [`Cae::features`] runs on rayon's threads.
#[derive(Debug)]
pub(crate) struct Plan {
    height: usize,
    width: usize,
    channels: usize,
    features: usize,
    isa: Isa,
    convs: Vec<ConvLayer>,
    fc1: Sparse,
    fc2: Dense,
    /// Per conv layer and fc1 (last): the stage index + 1 when shared, 0 when not.
    shared: Vec<usize>,
    stages: Vec<Stage>,
}

/// A buffer of [`Shared::storage`] as a raw pointer and length.
#[derive(Clone, Copy, Debug)]
struct RawBuf {
    ptr: *mut f32,
    len: usize,
}

/// What the calling thread and the helper thread share.
///
/// The buffers are written through raw pointers only, under this protocol:
/// a shared stage reads buffers that no one writes during it and writes
/// each output element in exactly one chunk; a chunk is run only by the
/// thread whose `fetch_add` on `state` claimed it; the calling thread
/// publishes a stage (a release store of `state`) only after everything
/// the stage reads is written, and reads a stage's output, or starts the
/// next stage or the next frame, only after `done` (release increments
/// after each chunk, acquire load) says every chunk is finished. Outside
/// shared stages only the calling thread touches the buffers.
#[derive(Debug)]
struct Shared {
    plan: Arc<Plan>,
    /// `[0]`: the frame (zero border); `[i + 1]`: conv `i`'s output; then
    /// fc1's and fc2's outputs. Only ever accessed through `bufs`.
    #[allow(dead_code)]
    storage: Vec<Aligned>,
    bufs: Vec<RawBuf>,
    /// Indices of the nonzero fc1 inputs (the first `nnz`), written by the
    /// calling thread before the fc1 stage. Only accessed through `idx`.
    #[allow(dead_code)]
    idx_storage: Vec<u32>,
    idx: *mut u32,
    nnz: AtomicUsize,
    /// `(stage + 1) << 32 | next chunk`; 0 between stages.
    state: AtomicU64,
    /// Chunks finished in the current stage.
    done: AtomicUsize,
    /// Tells the helper thread to exit.
    stop: AtomicBool,
    /// Set by the helper thread if a chunk panicked (a bug); it then exits.
    failed: AtomicBool,
    /// Tests: `(stage + 1) << 32 | chunk` of a chunk that panics, on
    /// whichever thread claims it (0: none).
    #[cfg(test)]
    panic_at: AtomicU64,
}

// SAFETY: the raw buffer pointers are only dereferenced under the protocol
// documented on `Shared`, which never lets two threads access the same
// element concurrently unless both only read it.
unsafe impl Sync for Shared {}
// SAFETY: the pointers point into `storage` and `idx_storage`, owned by
// the same value.
unsafe impl Send for Shared {}

impl Shared {
    fn hidden_buf(&self) -> RawBuf {
        self.bufs[self.plan.convs.len() + 1]
    }
    fn out_buf(&self) -> RawBuf {
        self.bufs[self.plan.convs.len() + 2]
    }

    /// Runs chunk `c` of stage `s`.
    ///
    /// # Safety
    /// The caller holds the claim on this chunk under the protocol on
    /// [`Shared`].
    unsafe fn run_chunk(&self, s: usize, c: usize) {
        #[cfg(test)]
        if self.panic_at.load(Ordering::Relaxed) == ((s as u64 + 1) << 32 | c as u64) {
            panic!("test: chunk {c} of stage {s} panics");
        }
        let st = self.plan.stages[s];
        match st.kind {
            StageKind::Conv(i) => {
                let l = &self.plan.convs[i];
                let (src, dst) = (self.bufs[i], self.bufs[i + 1]);
                let p0 = c * st.chunk;
                let p1 = (p0 + st.chunk).min(l.positions());
                let src = std::slice::from_raw_parts(src.ptr, src.len);
                conv(self.plan.isa, l, src, dst, p0..p1);
            }
            StageKind::Fc1 => {
                let d = &self.plan.fc1;
                let v0 = c * st.chunk;
                let v1 = (v0 + st.chunk).min(d.vectors());
                self.fc1(v0..v1);
            }
        }
    }

    /// Output vectors `vecs` of fc1 from the conv output and the nonzero
    /// list.
    ///
    /// # Safety
    /// Neither input is being written, and the outputs of `vecs` belong
    /// to the caller (protocol above).
    unsafe fn fc1(&self, vecs: Range<usize>) {
        let x = self.bufs[self.plan.convs.len()];
        let x = std::slice::from_raw_parts(x.ptr, x.len);
        let nnz = self.nnz.load(Ordering::Relaxed);
        let idx = std::slice::from_raw_parts(self.idx, nnz);
        sparse(
            self.plan.isa,
            &self.plan.fc1,
            x,
            idx,
            vecs,
            self.hidden_buf(),
        );
    }

    /// Lists the nonzero fc1 inputs.
    ///
    /// # Safety
    /// No stage is published.
    unsafe fn list_nonzeros(&self) {
        let x = self.bufs[self.plan.convs.len()];
        let x = std::slice::from_raw_parts(x.ptr, x.len);
        let idx = std::slice::from_raw_parts_mut(self.idx, x.len());
        let mut n = 0;
        for (i, &v) in x.iter().enumerate() {
            // Branch-free: always write, advance on nonzero.
            idx[n] = i as u32;
            n += (v != 0.0) as usize;
        }
        self.nnz.store(n, Ordering::Relaxed);
    }

    /// Claims one chunk from `state` and runs it; false when the current
    /// stage has no chunk left (or there is none).
    fn claim_and_run(&self) -> bool {
        let old = self.state.fetch_add(1, Ordering::AcqRel);
        let (tag, c) = ((old >> 32) as usize, (old & 0xffff_ffff) as usize);
        if tag == 0 || c >= self.plan.stages[tag - 1].chunks {
            return false;
        }
        // Counts the chunk as finished even if it unwinds, so that the
        // calling thread never waits forever for it nor starts the next
        // stage while it runs.
        let _finish = Finish(self);
        // SAFETY: the fetch_add above claimed chunk `c` of stage `tag - 1`
        // for this thread alone; its acquire half makes the stage's inputs
        // visible (protocol on `Shared`).
        unsafe { self.run_chunk(tag - 1, c) };
        true
    }

    /// True when the current stage (if any) has chunks left to claim.
    fn work_left(&self) -> bool {
        let cur = self.state.load(Ordering::Acquire);
        let (tag, c) = ((cur >> 32) as usize, (cur & 0xffff_ffff) as usize);
        tag != 0 && c < self.plan.stages[tag - 1].chunks
    }

    /// The helper thread: takes chunks of whatever stage is published,
    /// spins a little for the next one, then parks until woken.
    fn helper(&self) {
        let mut idle_since: Option<std::time::Instant> = None;
        let mut spins = 0u32;
        while !self.stop.load(Ordering::Acquire) {
            if self.work_left() {
                let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    self.claim_and_run();
                }));
                if run.is_err() {
                    // `Finish` has set `failed` and counted the chunk.
                    return;
                }
                idle_since = None;
                continue;
            }
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) {
                let now = std::time::Instant::now();
                match idle_since {
                    None => idle_since = Some(now),
                    Some(t) if now - t > HELPER_SPIN => {
                        std::thread::park();
                        idle_since = None;
                    }
                    Some(_) => {}
                }
            }
        }
    }
}

/// Marks a claimed chunk finished when dropped, also when its kernel
/// panicked (then the encoder stops sharing: `failed`).
struct Finish<'a>(&'a Shared);

impl Drop for Finish<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            // Before the release increment below, which publishes it.
            self.0.failed.store(true, Ordering::Relaxed);
        }
        self.0.done.fetch_add(1, Ordering::Release);
    }
}

/// The helper thread of a [`FrameEncoder`].
#[derive(Debug)]
struct Helper {
    handle: Option<std::thread::JoinHandle<()>>,
    thread: std::thread::Thread,
    chooser: Chooser,
}

/// Frames per epoch of [`Chooser`].
const EPOCH: usize = 32;
/// Every `EXPLORE`-th epoch tries the way not preferred.
const EXPLORE: u32 = 16;

/// Decides from measured frame times whether sharing the work with the
/// helper thread pays. It does when the other core is free (about 1.7x
/// faster on the 2-core machine) and does not when other processes keep
/// both cores busy (slower than one thread). Epochs of [`EPOCH`] frames
/// each run one way; the first two try both, then every [`EXPLORE`]-th
/// epoch tries the way not preferred, and the preference follows the
/// lower epoch median (switching only for a 5% gain). The features do
/// not depend on the choice: every value is computed the same way by
/// either thread.
#[derive(Debug)]
struct Chooser {
    prefer_helper: bool,
    epoch: u32,
    len: usize,
    times: [f32; EPOCH],
    /// Latest epoch medians, `[alone, with helper]` (seconds); NaN when not
    /// yet measured.
    median: [f32; 2],
}

impl Chooser {
    fn new() -> Chooser {
        Chooser {
            prefer_helper: true,
            epoch: 0,
            len: 0,
            times: [0.0; EPOCH],
            median: [f32::NAN; 2],
        }
    }

    /// Whether this frame runs with the helper.
    fn use_helper(&self) -> bool {
        match self.epoch {
            0 => true,
            1 => false,
            e if e % EXPLORE == 0 => !self.prefer_helper,
            _ => self.prefer_helper,
        }
    }

    /// Records a frame's time (`team`: it ran with the helper).
    fn record(&mut self, team: bool, t: std::time::Duration) {
        self.times[self.len] = t.as_secs_f32();
        self.len += 1;
        if self.len < EPOCH {
            return;
        }
        self.len = 0;
        self.times.sort_unstable_by(f32::total_cmp);
        self.median[team as usize] = 0.5 * (self.times[EPOCH / 2 - 1] + self.times[EPOCH / 2]);
        let [alone, helper] = self.median;
        if self.prefer_helper && alone < 0.95 * helper {
            self.prefer_helper = false;
        } else if !self.prefer_helper && helper < 0.95 * alone {
            self.prefer_helper = true;
        }
        self.epoch = self.epoch.checked_add(1).unwrap_or(2);
    }
}

/// Prepared single-frame encoder (weights prepacked, eval-mode batch norm
/// folded into the convs).
///
/// [`FrameEncoder::new`] takes a snapshot of a [`Cae`]'s current weights
/// (later training of the model does not reach the encoder; build a new
/// one). [`FrameEncoder::encode_rgb8`] computes the same features as
/// [`Cae::features`] (evaluation mode, pixels / 255) for one `u8` frame,
/// without candle tensors and without allocating; it agrees with
/// `Cae::features` to about 1e-6, and its output does not depend on
/// threads or timing.
///
/// Threads: when rayon's pool and the machine both have at least two
/// threads (`RAYON_NUM_THREADS=1` turns it off), the encoder owns one
/// helper thread that can take a share of the large layers (the
/// convolutions with over 4 M multiply-adds and the first fully connected
/// layer) while the calling thread works on them too. The work is handed
/// out in small chunks that either thread claims, so a helper that is
/// busy elsewhere or starts late only takes less; between frames it parks.
/// Whether a frame is shared at all is decided from the measured frame
/// times, in epochs of 32 frames: on the 2-core machine sharing is about
/// 1.7 times faster when the other core is free and slower when other
/// processes keep both cores busy. Dropping the encoder stops the thread.
///
/// ```
/// use cae::{Cae, CaeConfig, FrameEncoder, Frames};
///
/// let config = CaeConfig {
///     height: 16,
///     width: 16,
///     conv_channels: vec![8, 4],
///     hidden: 32,
///     features: 4,
///     ..CaeConfig::default()
/// };
/// let cae = Cae::new(config, 1)?;
/// let mut encoder = FrameEncoder::new(&cae)?;
/// assert_eq!((encoder.dim(), encoder.image_size()), (4, (16, 16)));
/// let frame: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 7 % 256) as u8).collect();
/// let mut z = [0f32; 4];
/// encoder.encode_rgb8(&frame, &mut z)?;
/// let reference = cae.features(&Frames::new(&frame, 16, 16, 3)?, 1)?;
/// assert!(z.iter().zip(&reference).all(|(a, b)| (a - b).abs() < 1e-5));
/// # Ok::<(), cae::Error>(())
/// ```
pub struct FrameEncoder {
    shared: Arc<Shared>,
    helper: Option<Helper>,
}

impl std::fmt::Debug for FrameEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = &self.shared.plan;
        f.debug_struct("FrameEncoder")
            .field("height", &p.height)
            .field("width", &p.width)
            .field("channels", &p.channels)
            .field("features", &p.features)
            .field("kernels", &p.isa)
            .field("helper_thread", &self.helper.is_some())
            .finish()
    }
}

impl FrameEncoder {
    /// Prepares an encoder from `cae`'s current weights (a snapshot):
    /// folds the batch-norm running statistics and affine maps into the
    /// convolutions, repacks every weight for the kernels, allocates all
    /// buffers and, on a machine with two or more threads, starts the
    /// helper thread. It runs the kernels of [`crate::isa`] at this moment
    /// ([`FrameEncoder::isa`]).
    ///
    /// The thread count is rayon's (`RAYON_NUM_THREADS`, capped by the
    /// cores). Asking rayon starts its global pool if nothing has yet, so
    /// configure a custom global pool (`ThreadPoolBuilder::build_global`)
    /// before the first encoder.
    pub fn new(cae: &Cae) -> Result<FrameEncoder> {
        let threads = rayon::current_num_threads()
            .min(std::thread::available_parallelism().map_or(1, |n| n.get()));
        let sharing = if threads >= 2 {
            Sharing::Large
        } else {
            Sharing::Off
        };
        Self::with_options(cae, isa(), sharing)
    }

    /// An encoder that works on the calling thread alone (no helper
    /// thread), for callers that run several encoders side by side, one
    /// per core. Its features equal [`FrameEncoder::new`]'s bit for bit.
    pub fn single_threaded(cae: &Cae) -> Result<FrameEncoder> {
        Self::with_options(cae, isa(), Sharing::Off)
    }

    /// [`FrameEncoder::new`] with the given kernels and sharing (a helper
    /// thread when any layer is shared).
    pub(crate) fn with_options(cae: &Cae, isa: Isa, sharing: Sharing) -> Result<FrameEncoder> {
        let plan = Arc::new(prepare(cae, isa, sharing)?);
        Ok(Self::from_plan(plan, sharing != Sharing::Off))
    }

    /// An encoder on a prepared plan: its own buffers and, with `helper`
    /// and a plan with shared stages, its helper thread.
    pub(crate) fn from_plan(plan: Arc<Plan>, helper: bool) -> FrameEncoder {
        let mut storage: Vec<Aligned> =
            buffer_lens(&plan).into_iter().map(Aligned::zeros).collect();
        let bufs = storage
            .iter_mut()
            .map(|b| {
                let s = b.as_mut_slice();
                RawBuf {
                    ptr: s.as_mut_ptr(),
                    len: s.len(),
                }
            })
            .collect();
        let with_helper = helper && !plan.stages.is_empty();
        let mut idx_storage = vec![0u32; plan.fc1.n_in];
        let idx = idx_storage.as_mut_ptr();
        let shared = Arc::new(Shared {
            plan,
            storage,
            bufs,
            idx_storage,
            idx,
            nnz: AtomicUsize::new(0),
            state: AtomicU64::new(0),
            done: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            failed: AtomicBool::new(false),
            #[cfg(test)]
            panic_at: AtomicU64::new(0),
        });
        let helper = if with_helper {
            let sh = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("cae-frame-encoder".into())
                .spawn(move || sh.helper())
                .ok()
                .map(|handle| Helper {
                    thread: handle.thread().clone(),
                    handle: Some(handle),
                    chooser: Chooser::new(),
                })
        } else {
            None
        };
        FrameEncoder { shared, helper }
    }

    /// The conv stack of a frame of the right length, on the calling
    /// thread alone, into `x` (fc1's input, channels-last; for
    /// [`Cae::features`]).
    pub(crate) fn convs_alone(&mut self, rgb: &[u8], x: &mut [f32]) {
        let shared = Arc::clone(&self.shared);
        let plan = &shared.plan;
        assert!(rgb.len() == plan.frame_len() && x.len() == plan.fc1.n_in);
        self.run_convs(rgb, false);
        let src = shared.bufs[plan.convs.len()];
        // SAFETY: no stage is published (`run_convs` without the helper).
        x.copy_from_slice(unsafe { std::slice::from_raw_parts(src.ptr, src.len) });
    }

    /// Number of features per frame (10 for Table II).
    pub fn dim(&self) -> usize {
        self.shared.plan.features
    }

    /// `(height, width)` of the frames the encoder takes (112 x 112 for Table II).
    pub fn image_size(&self) -> (usize, usize) {
        (self.shared.plan.height, self.shared.plan.width)
    }

    /// The kernel set this encoder runs: [`crate::isa`] when it was
    /// prepared (see [`Isa`]).
    pub fn isa(&self) -> Isa {
        self.shared.plan.isa
    }

    /// Threads that can work on one frame: 2 with the helper thread, 1
    /// without (whether a frame is shared is decided from frame times, as
    /// described on [`FrameEncoder`]).
    pub fn threads(&self) -> usize {
        1 + usize::from(self.helper.is_some())
    }

    /// Encodes one frame into `out`, which must hold [`FrameEncoder::dim`]
    /// values.
    ///
    /// `rgb`: height*width*3 bytes, row-major RGB8, the same preprocessing as Cae::features.
    /// (For a model with another channel count, `height * width * channels`
    /// bytes, channels last.) Pixels are scaled by 1/255 as
    /// [`crate::Frames::to_tensor`] does, batch norm uses the running
    /// statistics, and the features are the sigmoid outputs in (0, 1).
    /// A buffer of the wrong length is an [`Error::BufferLength`] naming
    /// it, and nothing is written.
    pub fn encode_rgb8(&mut self, rgb: &[u8], out: &mut [f32]) -> Result<()> {
        let plan = &self.shared.plan;
        let frame = plan.height * plan.width * plan.channels;
        if rgb.len() != frame {
            return Err(Error::BufferLength {
                what: format!(
                    "frame ({}x{}x{} bytes)",
                    plan.height, plan.width, plan.channels
                ),
                expected: frame,
                got: rgb.len(),
            });
        }
        if out.len() != plan.features {
            return Err(Error::BufferLength {
                what: "feature output".into(),
                expected: plan.features,
                got: out.len(),
            });
        }
        let start = std::time::Instant::now();
        let team = self.helper.as_ref().is_some_and(|h| h.chooser.use_helper());
        self.run(rgb, out, team);
        if let Some(h) = &mut self.helper {
            h.chooser.record(team, start.elapsed());
        }
        Ok(())
    }

    /// The forward pass (`team`: share the large layers with the helper).
    fn run(&mut self, rgb: &[u8], out: &mut [f32], team: bool) {
        let shared = Arc::clone(&self.shared);
        let sh = &*shared;
        let plan = &sh.plan;
        self.run_convs(rgb, team);
        let n = plan.convs.len();
        // SAFETY: no stage is published.
        unsafe { sh.list_nonzeros() };
        self.stage(team, plan.shared[n], |sh| {
            // SAFETY: no stage is published.
            unsafe { sh.fc1(0..sh.plan.fc1.vectors()) }
        });
        let hidden = sh.hidden_buf();
        // SAFETY: no stage is published; `hidden` is complete.
        let hidden = unsafe { std::slice::from_raw_parts(hidden.ptr, hidden.len) };
        // SAFETY: no stage is published, so the output buffer is this
        // thread's.
        unsafe { plan.fc2_sigmoid(hidden, sh.out_buf(), out) };
    }

    /// The frame's conv stack, up to the last conv output in `bufs[n]`.
    fn run_convs(&mut self, rgb: &[u8], team: bool) {
        let shared = Arc::clone(&self.shared);
        let sh = &*shared;
        let plan = &sh.plan;
        if team {
            if let Some(h) = &self.helper {
                // Wake it now; it is running by the first shared stage.
                h.thread.unpark();
            }
        }
        // SAFETY (this block and the stages below): no stage is published,
        // so the helper touches no buffer (protocol on `Shared`).
        unsafe { load_frame(plan, rgb, sh.bufs[0]) };
        for i in 0..plan.convs.len() {
            self.stage(team, plan.shared[i], |sh| {
                let l = &sh.plan.convs[i];
                let (src, dst) = (sh.bufs[i], sh.bufs[i + 1]);
                // SAFETY: no stage is published (see above); the plan's
                // `isa` runs on this CPU.
                unsafe {
                    let src = std::slice::from_raw_parts(src.ptr, src.len);
                    conv(sh.plan.isa, l, src, dst, 0..l.positions());
                }
            });
        }
    }

    /// Runs stage `tag - 1` shared with the helper thread, or, for `tag ==
    /// 0`, without `team` or without a helper, `alone` on the calling thread.
    fn stage(&mut self, team: bool, tag: usize, alone: impl FnOnce(&Shared)) {
        let sh = &*self.shared;
        let Some(h) = self
            .helper
            .as_ref()
            .filter(|_| team && tag > 0 && !sh.failed.load(Ordering::Acquire))
        else {
            alone(sh);
            return;
        };
        let chunks = sh.plan.stages[tag - 1].chunks;
        sh.done.store(0, Ordering::Relaxed);
        sh.state.store((tag as u64) << 32, Ordering::Release);
        h.thread.unpark();
        // A panic in one of this thread's chunks must not leave the stage
        // published with the helper still in it: the caller could catch
        // the panic and encode again while the helper writes the buffers.
        let run =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| while sh.claim_and_run() {}));
        // Nothing more of the stage can be claimed once it is withdrawn;
        // wait for every chunk that was (all of them, unless a chunk of
        // this thread panicked).
        let claimed = ((sh.state.swap(0, Ordering::AcqRel) & 0xffff_ffff) as usize).min(chunks);
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) < claimed {
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(1024) {
                std::thread::yield_now();
            }
        }
        if let Err(panic) = run {
            std::panic::resume_unwind(panic);
        }
        if sh.failed.load(Ordering::Acquire) {
            // The helper has exited; redo the stage on this thread.
            alone(sh);
        }
    }
}

impl Drop for FrameEncoder {
    fn drop(&mut self) {
        if let Some(h) = &mut self.helper {
            self.shared.stop.store(true, Ordering::Release);
            h.thread.unpark();
            if let Some(handle) = h.handle.take() {
                // The helper catches panics of its chunks, so joining does
                // not fail; if it did, it is not worth a panic in `drop`.
                let _ = handle.join();
            }
        }
    }
}

/// Writes `rgb / 255` into the interior of the zero-bordered input buffer.
///
/// # Safety
/// `buf` is the frame buffer of `plan`, and no other thread accesses it.
unsafe fn load_frame(plan: &Plan, rgb: &[u8], buf: RawBuf) {
    const INV: f32 = 1.0 / 255.0;
    let row = plan.width * plan.channels;
    let padded_row = (plan.width + 2 * PADDING) * plan.channels;
    let buf = std::slice::from_raw_parts_mut(buf.ptr, buf.len);
    for (y, src) in rgb.chunks_exact(row).enumerate() {
        let o = (y + PADDING) * padded_row + PADDING * plan.channels;
        for (d, &v) in buf[o..o + row].iter_mut().zip(src) {
            *d = v as f32 * INV;
        }
    }
}

/// Frames per piece of conv work in [`features`].
const FRAMES_PER_JOB: usize = 4;
/// Frames per fc1 matrix product in [`features`].
const GEMM_FRAMES: usize = 64;

/// [`Cae::features`] for many frames, `GEMM_FRAMES` at a time: one prepared
/// plan; the conv stacks frame by frame on rayon's pool (each thread with
/// its own buffers); fc1 as one matrix product for all the frames (the
/// weights read once per chunk, not once per frame); fc2 and the sigmoid
/// per frame. `frames` must fit the model (checked by the caller).
pub(crate) fn features(cae: &Cae, frames: &Frames<'_>) -> Result<Vec<f32>> {
    features_of(cae, frames, None)
}

/// [`features`] of the frames at `indices` (all, in order, when `None`),
/// `GEMM_FRAMES` indices at a time. Each frame's features are those of
/// [`features`]: its conv stack runs alone, and fc1's products are
/// per row.
pub(crate) fn features_of(
    cae: &Cae,
    frames: &Frames<'_>,
    indices: Option<&[usize]>,
) -> Result<Vec<f32>> {
    let plan = Arc::new(prepare(cae, isa(), Sharing::Off)?);
    let (d, fl, n_in, m) = (
        plan.features,
        plan.frame_len(),
        plan.fc1.n_in,
        plan.fc1.n_out_pad,
    );
    if frames.frame_len() != fl {
        return Err(Error::BadInput(format!(
            "frames of {} bytes for a model taking {fl}",
            frames.frame_len()
        )));
    }
    // Up to GEMM_FRAMES frames at a time (within one buffer of the view
    // when all are asked for).
    let batches: Vec<Vec<&[u8]>> = match indices {
        None => frames
            .runs()
            .iter()
            .flat_map(|r| r.chunks(GEMM_FRAMES * fl))
            .map(|px| px.chunks_exact(fl).collect())
            .collect(),
        Some(ix) => ix
            .chunks(GEMM_FRAMES)
            .map(|c| {
                c.iter()
                    .map(|&i| {
                        frames.frame(i).ok_or(Error::FrameIndex {
                            index: i,
                            len: frames.len(),
                        })
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<_>>()?,
    };
    let count: usize = batches.iter().map(Vec::len).sum();
    let mut out = vec![0f32; count * d];
    let mut x = vec![0f32; GEMM_FRAMES * n_in];
    let mut yt = vec![0f32; m * GEMM_FRAMES];
    let mut hidden = vec![0f32; m];
    let mut z = vec![0f32; plan.fc2.n_out_pad];
    let mut outs = out.as_mut_slice();
    let chunks = batches.iter().map(|batch| {
        let (o, rest) = std::mem::take(&mut outs).split_at_mut(batch.len() * d);
        outs = rest;
        (o, batch)
    });
    for (out, batch) in chunks {
        let b = batch.len();
        x[..b * n_in]
            .par_chunks_mut(n_in)
            .zip(batch.par_iter())
            .with_min_len(FRAMES_PER_JOB)
            .for_each_init(
                || FrameEncoder::from_plan(Arc::clone(&plan), false),
                |enc, (row, frame)| enc.convs_alone(frame, row),
            );
        // Y [b, m] = X [b, n_in] W1^T, W1^T being fc1's stored [n_in, m];
        // Y column-major (the faster orientation for these shapes).
        matmul(
            b,
            m,
            n_in,
            &mut yt[..m * b],
            Strides { rs: 1, cs: b },
            false,
            &x[..b * n_in],
            Strides::row_major(n_in),
            plan.fc1.weights.as_slice(),
            Strides::row_major(m),
            gemm_par(b * m * n_in),
        );
        for (i, o) in out.chunks_exact_mut(d).enumerate() {
            for ((h, col), bias) in hidden
                .iter_mut()
                .zip(yt.chunks_exact(b))
                .zip(&plan.fc1.bias)
            {
                *h = (col[i] + bias).max(0.0);
            }
            let zb = RawBuf {
                ptr: z.as_mut_ptr(),
                len: z.len(),
            };
            // SAFETY: `zb` is the local buffer `z`, not aliased.
            unsafe { plan.fc2_sigmoid(&hidden, zb, o) };
        }
    }
    Ok(out)
}

/// Lengths of an encoder's buffers: the frame (zero border), every conv's
/// output, fc1's and fc2's outputs.
fn buffer_lens(plan: &Plan) -> Vec<usize> {
    let mut lens = vec![(plan.height + 2 * PADDING) * (plan.width + 2 * PADDING) * plan.channels];
    lens.extend(plan.convs.iter().map(ConvLayer::out_len));
    lens.push(plan.fc1.n_out_pad);
    lens.push(plan.fc2.n_out_pad);
    lens
}

impl Plan {
    fn frame_len(&self) -> usize {
        self.height * self.width * self.channels
    }

    /// `out = sigmoid(fc2(hidden))`, with `z` (fc2's padded output) as scratch.
    ///
    /// # Safety
    /// `z` points to `z.len` floats that are the caller's alone.
    unsafe fn fc2_sigmoid(&self, hidden: &[f32], z: RawBuf, out: &mut [f32]) {
        let d = &self.fc2;
        // SAFETY: `z` is the caller's alone; the plan's `isa` runs on this CPU.
        unsafe { dense(self.isa, d, hidden, false, 0..d.blocks(), z) };
        // SAFETY: as above, and just written.
        let z = unsafe { std::slice::from_raw_parts(z.ptr, z.len) };
        for (o, &v) in out.iter_mut().zip(z) {
            *o = sigmoid(v);
        }
    }
}

/// Folds, packs and plans, for the kernels of `isa` or, if the CPU lacks
/// them, the highest level below.
pub(crate) fn prepare(cae: &Cae, isa: Isa, sharing: Sharing) -> Result<Plan> {
    // The unsafe kernel dispatch relies on this clamp.
    let isa = isa.clamp_to_cpu();
    let config = cae.config();
    config.validate()?;
    let mut values: HashMap<&str, Vec<f32>> = HashMap::new();
    for p in cae
        .params()
        .iter()
        .filter(|p| p.spec.name.starts_with("encoder."))
    {
        let v = p.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        values.insert(p.spec.name.as_str(), v);
    }
    let get = |name: String| -> Result<&Vec<f32>> {
        values
            .get(name.as_str())
            .ok_or_else(|| Error::Config(format!("internal: no parameter {name}")))
    };
    let (h0, w0, c0) = (config.height, config.width, config.channels);
    let n = config.conv_channels.len();
    let mut convs = Vec::with_capacity(n);
    let (mut h, mut w, mut cin, mut cs) = (h0, w0, c0, c0);
    for (i, &cout) in config.conv_channels.iter().enumerate() {
        let weight = get(format!("encoder.conv{i}.weight"))?;
        let bias = get(format!("encoder.conv{i}.bias"))?;
        // Eval-mode batch norm: y = (x - mean) * gamma / sqrt(var + eps) + beta.
        let (scale, shift): (Vec<f64>, Vec<f64>) = if config.batch_norm {
            let g = get(format!("encoder.bn{i}.weight"))?;
            let b = get(format!("encoder.bn{i}.bias"))?;
            let m = get(format!("encoder.bn{i}.running_mean"))?;
            let v = get(format!("encoder.bn{i}.running_var"))?;
            (0..cout)
                .map(|c| {
                    let s = g[c] as f64 / (v[c] as f64 + config.bn_eps).sqrt();
                    (s, b[c] as f64 - m[c] as f64 * s)
                })
                .unzip()
        } else {
            (vec![1.0; cout], vec![0.0; cout])
        };
        let geometry = ConvGeometry {
            h,
            w,
            cin,
            cs,
            cout,
            out_border: if i + 1 < n { PADDING } else { 0 },
        };
        let layer = pack_conv(&geometry, weight, bias, &scale, &shift);
        (h, w, cin, cs) = (layer.oh, layer.ow, cout, layer.cpad);
        convs.push(layer);
    }
    // fc1: columns from the [c, h, w] flattening to [h, w, cpad].
    let (fh, fw, fc) = (h, w, cin);
    let hidden = config.hidden;
    let fc1_w = get("encoder.fc1.weight".into())?;
    let fc1_b = get("encoder.fc1.bias".into())?;
    let n_in = fh * fw * cs;
    let fc1 = pack_sparse(hidden, n_in, fc1_b, |o, i| {
        let (pix, c) = (i / cs, i % cs);
        (c < fc).then(|| fc1_w[(o * fc + c) * fh * fw + pix])
    });
    let fc2_w = get("encoder.fc2.weight".into())?;
    let fc2_b = get("encoder.fc2.bias".into())?;
    let features = config.features;
    let fc2 = pack_dense(features, fc1.n_out_pad, fc2_b, |o, i| {
        (i < hidden).then(|| fc2_w[o * hidden + i])
    });
    check_buffers(
        (h0 + 2 * PADDING) * (w0 + 2 * PADDING) * c0,
        &convs,
        &fc1,
        &fc2,
    )?;
    let (stages, shared) = shared_stages(&convs, &fc1, sharing);
    Ok(Plan {
        height: h0,
        width: w0,
        channels: c0,
        features,
        isa,
        convs,
        fc1,
        fc2,
        shared,
        stages,
    })
}

/// A convolution's geometry: an `h x w` input of `cin` channels stored
/// with stride `cs` (the previous layer's padded count), `cout` outputs
/// with a zero border of `out_border` (the next convolution's padding).
#[derive(Clone, Copy)]
struct ConvGeometry {
    h: usize,
    w: usize,
    cin: usize,
    cs: usize,
    cout: usize,
    out_border: usize,
}

/// Packs one convolution: output channels padded to whole vectors and dealt
/// into groups of 4, 2 or 1 vectors, each group's weights laid out
/// `[ki][kj][ci][lane]` with batch norm's per-channel scale folded in, and
/// the bias with its shift.
fn pack_conv(
    g: &ConvGeometry,
    weight: &[f32],
    bias: &[f32],
    scale: &[f64],
    shift: &[f64],
) -> ConvLayer {
    let ConvGeometry {
        h,
        w,
        cin,
        cs,
        cout,
        out_border,
    } = *g;
    let cpad = cout.div_ceil(LANES) * LANES;
    let mut groups = Vec::new();
    let (mut c, mut woff) = (0, 0);
    let per_channel = KERNEL * KERNEL * cs;
    while c < cpad {
        let left = (cpad - c) / LANES;
        let nv = if left >= 4 {
            4
        } else if left >= 2 {
            2
        } else {
            1
        };
        groups.push(Group { c0: c, nv, woff });
        woff += per_channel * nv * LANES;
        c += nv * LANES;
    }
    // The plain kernel reads vector v's rows as whole rows of its group's
    // width starting at lane 16 v, so in the last group the last row runs
    // past the packed weights by up to 16 (nv - 1) floats: the slack's
    // zeros, never multiplied into an output.
    let mut packed = Aligned::zeros(woff + PLAIN_SLACK);
    let pw = packed.as_mut_slice();
    for g in &groups {
        let width = g.nv * LANES;
        for co in g.c0..(g.c0 + width).min(cout) {
            for ki in 0..KERNEL {
                for kj in 0..KERNEL {
                    for ci in 0..cin {
                        let src = weight[((co * cin + ci) * KERNEL + ki) * KERNEL + kj];
                        let k = (ki * KERNEL + kj) * cs + ci;
                        pw[g.woff + k * width + co - g.c0] = (src as f64 * scale[co]) as f32;
                    }
                }
            }
        }
    }
    let mut b = vec![0f32; cpad];
    for co in 0..cout {
        b[co] = (bias[co] as f64 * scale[co] + shift[co]) as f32;
    }
    ConvLayer {
        in_row: w + 2 * PADDING,
        cs,
        run: KERNEL * cs,
        oh: h / STRIDE,
        ow: w / STRIDE,
        cpad,
        out_border,
        groups,
        weights: packed,
        bias: b,
    }
}

/// Checks the buffer sizes the kernels rely on (asserted again, cheaply,
/// per call): each layer's input fits what the one before writes (the
/// padded frame of `frame_buf` floats first), and the fully connected
/// layers fit the last convolution and each other.
fn check_buffers(frame_buf: usize, convs: &[ConvLayer], fc1: &Sparse, fc2: &Dense) -> Result<()> {
    for (i, l) in convs.iter().enumerate() {
        let src = if i == 0 {
            frame_buf
        } else {
            convs[i - 1].out_len()
        };
        if src < l.in_len() {
            return Err(Error::Config(format!(
                "internal: conv {i} input does not fit its geometry"
            )));
        }
    }
    if convs[convs.len() - 1].out_len() != fc1.n_in || fc2.n_in != fc1.n_out_pad {
        return Err(Error::Config(
            "internal: fully connected layers do not fit".into(),
        ));
    }
    Ok(())
}

/// The stages worth sharing between two threads (by `sharing`: large
/// convolutions and a large fc1), and for each convolution and then fc1
/// the 1-based index of its stage (0: not shared).
fn shared_stages(convs: &[ConvLayer], fc1: &Sparse, sharing: Sharing) -> (Vec<Stage>, Vec<usize>) {
    let mut stages = Vec::new();
    let mut shared = Vec::new();
    let share = |size: usize, threshold: usize| match sharing {
        Sharing::Off => false,
        Sharing::Large => size >= threshold,
        #[cfg(test)]
        Sharing::All => true,
    };
    for (i, l) in convs.iter().enumerate() {
        let macs = l.positions() * l.cpad * KERNEL * l.run;
        if share(macs, SHARE_CONV_MACS) {
            let per = l.positions().div_ceil(CHUNKS * TILE_LCM).max(1) * TILE_LCM;
            stages.push(Stage {
                kind: StageKind::Conv(i),
                chunk: per,
                chunks: l.positions().div_ceil(per),
            });
            shared.push(stages.len());
        } else {
            shared.push(0);
        }
    }
    if share(fc1.n_in * fc1.n_out_pad, SHARE_FC_WEIGHTS) {
        let per = (fc1.vectors() / CHUNKS).max(1);
        stages.push(Stage {
            kind: StageKind::Fc1,
            chunk: per,
            chunks: fc1.vectors().div_ceil(per),
        });
        shared.push(stages.len());
    } else {
        shared.push(0);
    }
    (stages, shared)
}

/// Packs an `n_out x n_in` matrix given by `w(o, i)` (`None`: zero) into
/// blocks of 16 outputs, padding the outputs with zero rows.
fn pack_dense(
    n_out: usize,
    n_in: usize,
    bias: &[f32],
    w: impl Fn(usize, usize) -> Option<f32>,
) -> Dense {
    let n_out_pad = n_out.div_ceil(LANES) * LANES;
    let mut weights = Aligned::zeros(n_out_pad * n_in);
    let pw = weights.as_mut_slice();
    for o in 0..n_out {
        let (blk, lane) = (o / LANES, o % LANES);
        for i in 0..n_in {
            if let Some(v) = w(o, i) {
                pw[(blk * n_in + i) * LANES + lane] = v;
            }
        }
    }
    let mut b = vec![0f32; n_out_pad];
    b[..n_out].copy_from_slice(&bias[..n_out]);
    Dense {
        n_in,
        n_out_pad,
        weights,
        bias: b,
    }
}

/// Packs an `n_out x n_in` matrix given by `w(o, i)` (`None`: zero)
/// transposed, `[n_in][n_out_pad]`, padding the outputs with zeros.
fn pack_sparse(
    n_out: usize,
    n_in: usize,
    bias: &[f32],
    w: impl Fn(usize, usize) -> Option<f32>,
) -> Sparse {
    let n_out_pad = n_out.div_ceil(LANES) * LANES;
    let mut weights = Aligned::zeros(n_in * n_out_pad);
    let pw = weights.as_mut_slice();
    // A blocked transpose: 16 outputs (one cache line of the result) at a time.
    for o0 in (0..n_out).step_by(LANES) {
        for i in 0..n_in {
            for o in o0..(o0 + LANES).min(n_out) {
                if let Some(v) = w(o, i) {
                    pw[i * n_out_pad + o] = v;
                }
            }
        }
    }
    let mut b = vec![0f32; n_out_pad];
    b[..n_out].copy_from_slice(&bias[..n_out]);
    Sparse {
        n_in,
        n_out_pad,
        weights,
        bias: b,
    }
}

// ------------------------------------------------------------ dispatch --

/// Output positions `range` of one convolution layer: `dst` from `src`.
///
/// # Safety
/// `dst` points to `dst.len` writable floats whose outputs in `range` no
/// other thread reads or writes meanwhile, and this CPU runs `isa`
/// ([`Isa::is_available`]; [`prepare`] clamps every plan's level to the
/// CPU).
unsafe fn conv(isa: Isa, l: &ConvLayer, src: &[f32], dst: RawBuf, range: Range<usize>) {
    assert!(src.len() >= l.in_len() && dst.len >= l.out_len() && range.end <= l.positions());
    if range.is_empty() {
        return;
    }
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            for g in &l.groups {
                // SAFETY: the CPU has AVX-512F (checked when `isa` was
                // chosen); every window lies in `in_len` and every output
                // in `out_len` (asserted above); the caller owns the
                // outputs of `range`.
                unsafe {
                    match g.nv {
                        4 => avx512::conv_group::<6, 4>(l, g, src, dst.ptr, range.clone()),
                        2 => avx512::conv_group::<12, 2>(l, g, src, dst.ptr, range.clone()),
                        _ => avx512::conv_group::<14, 1>(l, g, src, dst.ptr, range.clone()),
                    }
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX2 and FMA (checked when `isa` was chosen);
        // bounds as above.
        Isa::Avx2 => unsafe { conv_avx2(l, src, dst.ptr, range) },
        // SAFETY: bounds as above.
        _ => unsafe { conv_plain(l, src, dst.ptr, range) },
    }
}

/// Output blocks `blocks` of `y = act(W x + b)` for a packed layer (`act`:
/// ReLU or identity).
///
/// # Safety
/// As [`conv`], for the outputs of `blocks`.
unsafe fn dense(isa: Isa, d: &Dense, x: &[f32], relu: bool, blocks: Range<usize>, y: RawBuf) {
    assert!(x.len() == d.n_in && y.len == d.n_out_pad && blocks.end <= d.blocks());
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512F; lengths asserted above; the caller
        // owns the outputs of `blocks`.
        Isa::Avx512 => unsafe { avx512::dense_blocks(d, x, relu, blocks, y.ptr) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX2 and FMA; as above.
        Isa::Avx2 => unsafe { dense_avx2(d, x, relu, blocks, y.ptr) },
        // SAFETY: as above.
        _ => unsafe { dense_plain(d, x, relu, blocks, y.ptr) },
    }
}

/// Output vectors `vecs` of `y = relu(W x + b)` from the rows of the
/// nonzero inputs `idx` only.
///
/// # Safety
/// As [`conv`], for the outputs of `vecs`.
unsafe fn sparse(isa: Isa, d: &Sparse, x: &[f32], idx: &[u32], vecs: Range<usize>, y: RawBuf) {
    assert!(x.len() == d.n_in && y.len == d.n_out_pad && vecs.end <= d.vectors());
    assert!(idx.iter().all(|&i| (i as usize) < d.n_in));
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512F; lengths and indices asserted
        // above; the caller owns the outputs of `vecs`.
        Isa::Avx512 => unsafe { avx512::sparse_rows(d, x, idx, vecs, y.ptr) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX2 and FMA; as above.
        Isa::Avx2 => unsafe { sparse_avx2(d, x, idx, vecs, y.ptr) },
        // SAFETY: as above.
        _ => unsafe { sparse_plain(d, x, idx, vecs, y.ptr) },
    }
}

// ------------------------------------------------------- plain kernels --

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sparse_avx2(d: &Sparse, x: &[f32], idx: &[u32], vecs: Range<usize>, y: *mut f32) {
    avx2::sparse_rows(d, x, idx, vecs, y)
}

/// The sparse fc1 in plain loops.
///
/// # Safety
/// `y` holds `d.n_out_pad` floats, the outputs of `vecs` belong to the caller.
#[inline(always)]
unsafe fn sparse_plain(d: &Sparse, x: &[f32], idx: &[u32], vecs: Range<usize>, y: *mut f32) {
    let (o0, o1) = (vecs.start * LANES, vecs.end * LANES);
    let y = std::slice::from_raw_parts_mut(y.add(o0), o1 - o0);
    y.copy_from_slice(&d.bias[o0..o1]);
    let w = d.weights.as_slice();
    for &i in idx {
        let i = i as usize;
        let xv = x[i];
        let row = &w[i * d.n_out_pad + o0..i * d.n_out_pad + o1];
        for (o, &wv) in y.iter_mut().zip(row) {
            *o += xv * wv;
        }
    }
    for o in y.iter_mut() {
        *o = o.max(0.0);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn conv_avx2(l: &ConvLayer, src: &[f32], dst: *mut f32, range: Range<usize>) {
    for g in &l.groups {
        avx2::conv_group::<{ avx2::CONV_NB }>(l, g, src, dst, range.clone());
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dense_avx2(d: &Dense, x: &[f32], relu: bool, blocks: Range<usize>, y: *mut f32) {
    avx2::dense_blocks(d, x, relu, blocks, y)
}

/// Positions per tile of the plain convolution: 2 positions x 16 channels
/// are 8 accumulators of 4 lanes (SSE2, NEON), with 4 weight registers
/// and the input 13 of the 16.
const PLAIN_NB: usize = 2;

/// Zeros after a convolution's packed weights, so that [`plain_tile`] can
/// read every vector's rows as whole rows of its group's width: the widest
/// group (four vectors).
const PLAIN_SLACK: usize = 4 * LANES;

/// The convolution in plain loops: for each 16-channel output vector, tiles
/// of [`PLAIN_NB`] output positions whose accumulators the compiler keeps
/// in registers (constant-bound loops, unrolled and vectorised for the
/// build's target). Every output sums bias then `a * w` in kernel-row
/// order, the product and the sum rounded apart, as a loop over one
/// position at a time would.
///
/// # Safety
/// `dst` holds `l.out_len()` floats, the outputs of `range` belong to the caller.
#[inline(always)]
unsafe fn conv_plain(l: &ConvLayer, src: &[f32], dst: *mut f32, range: Range<usize>) {
    let row_step = l.in_row * l.cs;
    let last = range.end - 1;
    for g in &l.groups {
        let stride = g.nv * LANES;
        for v in 0..g.nv {
            let c = g.c0 + v * LANES;
            let w = &l.weights.as_slice()[g.woff + v * LANES..];
            assert!(w.len() >= KERNEL * l.run * stride, "the packing's slack");
            let bias: &[f32; LANES] = l.bias[c..c + LANES].try_into().expect("a whole vector");
            let mut t = range.start;
            while t < range.end {
                let ins: [usize; PLAIN_NB] =
                    std::array::from_fn(|j| l.in_offset((t + j).min(last)));
                let acc = plain_tile(src, &ins, (row_step, l.run, stride), w, bias);
                for (j, a) in acc.iter().enumerate().take(range.end - t) {
                    let o = l.out_offset(t + j) + c;
                    let out = std::slice::from_raw_parts_mut(dst.add(o), LANES);
                    for (d, &x) in out.iter_mut().zip(a) {
                        *d = x.max(0.0);
                    }
                }
                t += PLAIN_NB;
            }
        }
    }
}

/// One tile of [`conv_plain`]: the pre-activations of `PLAIN_NB` positions
/// (input offsets `ins`) x one 16-channel vector whose weights start at
/// `w[0]`, rows `stride` floats apart. `geometry` is `(row_step, run,
/// stride)`. The loops are zips over exact chunks, so that the compiler
/// checks the lengths once per kernel row, not once per input value.
#[inline(always)]
fn plain_tile(
    src: &[f32],
    ins: &[usize; PLAIN_NB],
    geometry: (usize, usize, usize),
    w: &[f32],
    bias: &[f32; LANES],
) -> [[f32; LANES]; PLAIN_NB] {
    let (row_step, run, stride) = geometry;
    let mut acc = [*bias; PLAIN_NB];
    // Kernel row ki's weights are the `run` rows of `w[ki * run * stride..]`,
    // each whole (the packing's slack pads the last).
    for (ki, wk) in w.chunks_exact(run * stride).take(KERNEL).enumerate() {
        let [r0, r1]: [&[f32]; PLAIN_NB] = std::array::from_fn(|j| {
            let s = ins[j] + ki * row_step;
            &src[s..s + run]
        });
        for ((&x0, &x1), wrow) in r0.iter().zip(r1).zip(wk.chunks_exact(stride)) {
            let wv: &[f32; LANES] = wrow[..LANES].try_into().expect("a whole vector");
            let [a0, a1] = &mut acc;
            for ((o0, o1), &wk) in a0.iter_mut().zip(a1.iter_mut()).zip(wv) {
                *o0 += x0 * wk;
                *o1 += x1 * wk;
            }
        }
    }
    acc
}

/// The packed matrix-vector product in plain loops.
///
/// # Safety
/// `y` holds `d.n_out_pad` floats, the outputs of `blocks` belong to the caller.
#[inline(always)]
unsafe fn dense_plain(d: &Dense, x: &[f32], relu: bool, blocks: Range<usize>, y: *mut f32) {
    let w = d.weights.as_slice();
    for blk in blocks {
        let mut acc = [0f32; LANES];
        let wb = &w[blk * d.n_in * LANES..(blk + 1) * d.n_in * LANES];
        for (&xv, wr) in x.iter().zip(wb.chunks_exact(LANES)) {
            for (a, &wv) in acc.iter_mut().zip(wr) {
                *a += xv * wv;
            }
        }
        let yb = std::slice::from_raw_parts_mut(y.add(blk * LANES), LANES);
        for ((o, a), b) in yb.iter_mut().zip(acc).zip(&d.bias[blk * LANES..]) {
            let v = a + b;
            *o = if relu { v.max(0.0) } else { v };
        }
    }
}

// ----------------------------------------------------- AVX-512 kernels --

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{ConvLayer, Dense, Group, Sparse, KERNEL, LANES};

    /// One channel group of a convolution over output positions `range`,
    /// in tiles of `NB` positions (row-major over the output; the last
    /// tile repeats the range's last position and stores only the real ones).
    ///
    /// # Safety
    /// AVX-512F; `src.len() >= l.in_len()`, `dst` holds `l.out_len()`
    /// floats, `range` within the positions and its outputs the caller's,
    /// `g` one of `l.groups` with `g.nv == NV`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn conv_group<const NB: usize, const NV: usize>(
        l: &ConvLayer,
        g: &Group,
        src: &[f32],
        dst: *mut f32,
        range: Range<usize>,
    ) {
        let last = range.end - 1;
        let row_step = l.in_row * l.cs;
        let w = l.weights.as_slice().as_ptr().add(g.woff);
        let bias = l.bias.as_ptr().add(g.c0);
        let (inp, out) = (src.as_ptr(), dst.add(g.c0));
        let mut t = range.start;
        while t < range.end {
            let ins: [usize; NB] = std::array::from_fn(|j| l.in_offset((t + j).min(last)));
            let outs: [usize; NB] = std::array::from_fn(|j| l.out_offset((t + j).min(last)));
            tile::<NB, NV>(
                inp,
                &ins,
                row_step,
                l.run,
                w,
                bias,
                out,
                &outs,
                range.end - t,
            );
            t += NB;
        }
    }

    /// `NB` positions x `NV` vectors of output channels: bias, then every
    /// kernel row's run of `run` inputs against `NV` weight vectors each,
    /// then ReLU; stores the first `valid` positions.
    #[target_feature(enable = "avx512f")]
    // Constant-bound index loops over the accumulator array: unrolled,
    // the array lives in registers.
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    #[inline]
    unsafe fn tile<const NB: usize, const NV: usize>(
        inp: *const f32,
        ins: &[usize; NB],
        row_step: usize,
        run: usize,
        w: *const f32,
        bias: *const f32,
        out: *mut f32,
        outs: &[usize; NB],
        valid: usize,
    ) {
        let mut b = [_mm512_setzero_ps(); NV];
        for (v, bv) in b.iter_mut().enumerate() {
            *bv = _mm512_loadu_ps(bias.add(v * LANES));
        }
        let mut acc = [b; NB];
        let mut wp = w;
        for ki in 0..KERNEL {
            let p: [*const f32; NB] = std::array::from_fn(|j| inp.add(ins[j] + ki * row_step));
            for r in 0..run {
                let mut wv = [_mm512_setzero_ps(); NV];
                for (v, x) in wv.iter_mut().enumerate() {
                    *x = _mm512_loadu_ps(wp.add(v * LANES));
                }
                for j in 0..NB {
                    let a = _mm512_set1_ps(*p[j].add(r));
                    for v in 0..NV {
                        acc[j][v] = _mm512_fmadd_ps(a, wv[v], acc[j][v]);
                    }
                }
                wp = wp.add(NV * LANES);
            }
        }
        let zero = _mm512_setzero_ps();
        for j in 0..NB {
            if j < valid {
                for v in 0..NV {
                    _mm512_storeu_ps(out.add(outs[j] + v * LANES), _mm512_max_ps(acc[j][v], zero));
                }
            }
        }
    }

    /// Output vectors `vecs` of the sparse fc1: bias, then the rows of the
    /// nonzero inputs four at a time (the outputs stay in L1), then ReLU.
    ///
    /// # Safety
    /// AVX-512F; `x.len() == d.n_in`, every index below `d.n_in`, `y`
    /// holds `d.n_out_pad` floats, `vecs` within `0..d.vectors()` and
    /// their outputs the caller's.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn sparse_rows(
        d: &Sparse,
        x: &[f32],
        idx: &[u32],
        vecs: Range<usize>,
        y: *mut f32,
    ) {
        let (m, w) = (d.n_out_pad, d.weights.as_slice().as_ptr());
        let (o0, o1) = (vecs.start * LANES, vecs.end * LANES);
        let mut o = o0;
        while o < o1 {
            _mm512_storeu_ps(y.add(o), _mm512_loadu_ps(d.bias.as_ptr().add(o)));
            o += LANES;
        }
        let mut quads = idx.chunks_exact(4);
        for q in &mut quads {
            let r: [*const f32; 4] = std::array::from_fn(|k| w.add(q[k] as usize * m));
            let xs: [__m512; 4] = std::array::from_fn(|k| _mm512_set1_ps(x[q[k] as usize]));
            let mut o = o0;
            while o < o1 {
                let mut acc = _mm512_loadu_ps(y.add(o));
                for k in 0..4 {
                    acc = _mm512_fmadd_ps(xs[k], _mm512_loadu_ps(r[k].add(o)), acc);
                }
                _mm512_storeu_ps(y.add(o), acc);
                o += LANES;
            }
        }
        for &i in quads.remainder() {
            let (r, xv) = (w.add(i as usize * m), _mm512_set1_ps(x[i as usize]));
            let mut o = o0;
            while o < o1 {
                let acc = _mm512_fmadd_ps(xv, _mm512_loadu_ps(r.add(o)), _mm512_loadu_ps(y.add(o)));
                _mm512_storeu_ps(y.add(o), acc);
                o += LANES;
            }
        }
        let zero = _mm512_setzero_ps();
        let mut o = o0;
        while o < o1 {
            _mm512_storeu_ps(y.add(o), _mm512_max_ps(_mm512_loadu_ps(y.add(o)), zero));
            o += LANES;
        }
    }

    /// Output blocks `blocks` of a packed matrix-vector product.
    ///
    /// # Safety
    /// AVX-512F; `x.len() == d.n_in`, `y` holds `d.n_out_pad` floats,
    /// `blocks` within `0..d.blocks()` and their outputs the caller's.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dense_blocks(
        d: &Dense,
        x: &[f32],
        relu: bool,
        blocks: Range<usize>,
        y: *mut f32,
    ) {
        let n = d.n_in;
        let xp = x.as_ptr();
        for blk in blocks {
            let wb = d.weights.as_slice().as_ptr().add(blk * n * LANES);
            let mut a = [_mm512_setzero_ps(); 4];
            let mut i = 0;
            while i + 4 <= n {
                for (u, acc) in a.iter_mut().enumerate() {
                    let wv = _mm512_loadu_ps(wb.add((i + u) * LANES));
                    *acc = _mm512_fmadd_ps(_mm512_set1_ps(*xp.add(i + u)), wv, *acc);
                }
                i += 4;
            }
            while i < n {
                let wv = _mm512_loadu_ps(wb.add(i * LANES));
                a[0] = _mm512_fmadd_ps(_mm512_set1_ps(*xp.add(i)), wv, a[0]);
                i += 1;
            }
            let s = _mm512_add_ps(_mm512_add_ps(a[0], a[1]), _mm512_add_ps(a[2], a[3]));
            let mut s = _mm512_add_ps(s, _mm512_loadu_ps(d.bias.as_ptr().add(blk * LANES)));
            if relu {
                s = _mm512_max_ps(s, _mm512_setzero_ps());
            }
            _mm512_storeu_ps(y.add(blk * LANES), s);
        }
    }
}

// -------------------------------------------------------- AVX2 kernels --

/// The AVX2 + FMA kernels: the AVX-512 ones' structure on 8-lane
/// registers, each 16-lane output vector two of them.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{ConvLayer, Dense, Group, Sparse, KERNEL, LANES};

    /// Lanes of an AVX register of `f32`.
    const Y: usize = 8;
    /// Positions per conv tile: 6 positions x 2 registers (one 16-channel
    /// output vector) are 12 accumulators, with the 2 weight registers and
    /// the broadcast input 15 of the 16.
    pub(super) const CONV_NB: usize = 6;

    /// One channel group of a convolution over output positions `range`,
    /// one 16-channel vector of the group at a time, in tiles of `NB`
    /// positions (the last tile repeats the range's last position and
    /// stores only the real ones).
    ///
    /// # Safety
    /// AVX2 and FMA; `src.len() >= l.in_len()`, `dst` holds `l.out_len()`
    /// floats, `range` non-empty, within the positions and its outputs the
    /// caller's, `g` one of `l.groups`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn conv_group<const NB: usize>(
        l: &ConvLayer,
        g: &Group,
        src: &[f32],
        dst: *mut f32,
        range: Range<usize>,
    ) {
        let last = range.end - 1;
        let row_step = l.in_row * l.cs;
        let stride = g.nv * LANES;
        let inp = src.as_ptr();
        for v in 0..g.nv {
            let c = g.c0 + v * LANES;
            let w = l.weights.as_slice().as_ptr().add(g.woff + v * LANES);
            let (bias, out) = (l.bias.as_ptr().add(c), dst.add(c));
            let mut t = range.start;
            while t < range.end {
                let ins: [usize; NB] = std::array::from_fn(|j| l.in_offset((t + j).min(last)));
                let outs: [usize; NB] = std::array::from_fn(|j| l.out_offset((t + j).min(last)));
                let geometry = (row_step, l.run, stride);
                tile::<NB>(inp, &ins, geometry, w, bias, out, &outs, range.end - t);
                t += NB;
            }
        }
    }

    /// `NB` positions x one 16-channel output vector: bias, then every
    /// kernel row's run of `run` inputs against the vector's weights (rows
    /// `stride` floats apart), then ReLU; stores the first `valid`
    /// positions. `geometry` is `(row_step, run, stride)`.
    #[target_feature(enable = "avx2,fma")]
    // Constant-bound index loops over the accumulator array: unrolled,
    // the array lives in registers.
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    #[inline]
    unsafe fn tile<const NB: usize>(
        inp: *const f32,
        ins: &[usize; NB],
        geometry: (usize, usize, usize),
        w: *const f32,
        bias: *const f32,
        out: *mut f32,
        outs: &[usize; NB],
        valid: usize,
    ) {
        let (row_step, run, stride) = geometry;
        let b = [_mm256_loadu_ps(bias), _mm256_loadu_ps(bias.add(Y))];
        let mut acc = [b; NB];
        let mut wp = w;
        for ki in 0..KERNEL {
            let p: [*const f32; NB] = std::array::from_fn(|j| inp.add(ins[j] + ki * row_step));
            for r in 0..run {
                let w0 = _mm256_loadu_ps(wp);
                let w1 = _mm256_loadu_ps(wp.add(Y));
                for j in 0..NB {
                    let a = _mm256_broadcast_ss(&*p[j].add(r));
                    acc[j][0] = _mm256_fmadd_ps(a, w0, acc[j][0]);
                    acc[j][1] = _mm256_fmadd_ps(a, w1, acc[j][1]);
                }
                wp = wp.add(stride);
            }
        }
        let zero = _mm256_setzero_ps();
        for j in 0..NB {
            if j < valid {
                for h in 0..2 {
                    let o = out.add(outs[j] + h * Y);
                    _mm256_storeu_ps(o, _mm256_max_ps(acc[j][h], zero));
                }
            }
        }
    }

    /// Output vectors `vecs` of the sparse fc1: bias, then the rows of the
    /// nonzero inputs four at a time (the outputs stay in L1), then ReLU.
    ///
    /// # Safety
    /// AVX2 and FMA; `x.len() == d.n_in`, every index below `d.n_in`, `y`
    /// holds `d.n_out_pad` floats, `vecs` within `0..d.vectors()` and
    /// their outputs the caller's.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sparse_rows(
        d: &Sparse,
        x: &[f32],
        idx: &[u32],
        vecs: Range<usize>,
        y: *mut f32,
    ) {
        let (m, w) = (d.n_out_pad, d.weights.as_slice().as_ptr());
        let (o0, o1) = (vecs.start * LANES, vecs.end * LANES);
        let mut o = o0;
        while o < o1 {
            _mm256_storeu_ps(y.add(o), _mm256_loadu_ps(d.bias.as_ptr().add(o)));
            o += Y;
        }
        let mut quads = idx.chunks_exact(4);
        for q in &mut quads {
            let r: [*const f32; 4] = std::array::from_fn(|k| w.add(q[k] as usize * m));
            let xs: [__m256; 4] = std::array::from_fn(|k| _mm256_set1_ps(x[q[k] as usize]));
            let mut o = o0;
            while o < o1 {
                let mut acc = _mm256_loadu_ps(y.add(o));
                for k in 0..4 {
                    acc = _mm256_fmadd_ps(xs[k], _mm256_loadu_ps(r[k].add(o)), acc);
                }
                _mm256_storeu_ps(y.add(o), acc);
                o += Y;
            }
        }
        for &i in quads.remainder() {
            let (r, xv) = (w.add(i as usize * m), _mm256_set1_ps(x[i as usize]));
            let mut o = o0;
            while o < o1 {
                let acc = _mm256_fmadd_ps(xv, _mm256_loadu_ps(r.add(o)), _mm256_loadu_ps(y.add(o)));
                _mm256_storeu_ps(y.add(o), acc);
                o += Y;
            }
        }
        let zero = _mm256_setzero_ps();
        let mut o = o0;
        while o < o1 {
            _mm256_storeu_ps(y.add(o), _mm256_max_ps(_mm256_loadu_ps(y.add(o)), zero));
            o += Y;
        }
    }

    /// Output blocks `blocks` of a packed matrix-vector product: four
    /// pairs of accumulators per block (four inputs in flight).
    ///
    /// # Safety
    /// AVX2 and FMA; `x.len() == d.n_in`, `y` holds `d.n_out_pad` floats,
    /// `blocks` within `0..d.blocks()` and their outputs the caller's.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::needless_range_loop)]
    pub(super) unsafe fn dense_blocks(
        d: &Dense,
        x: &[f32],
        relu: bool,
        blocks: Range<usize>,
        y: *mut f32,
    ) {
        let n = d.n_in;
        let xp = x.as_ptr();
        for blk in blocks {
            let wb = d.weights.as_slice().as_ptr().add(blk * n * LANES);
            let mut a = [[_mm256_setzero_ps(); 2]; 4];
            let mut i = 0;
            while i + 4 <= n {
                for (u, acc) in a.iter_mut().enumerate() {
                    let xv = _mm256_set1_ps(*xp.add(i + u));
                    let row = wb.add((i + u) * LANES);
                    acc[0] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(row), acc[0]);
                    acc[1] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(row.add(Y)), acc[1]);
                }
                i += 4;
            }
            while i < n {
                let xv = _mm256_set1_ps(*xp.add(i));
                let row = wb.add(i * LANES);
                a[0][0] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(row), a[0][0]);
                a[0][1] = _mm256_fmadd_ps(xv, _mm256_loadu_ps(row.add(Y)), a[0][1]);
                i += 1;
            }
            let bias = d.bias.as_ptr().add(blk * LANES);
            for h in 0..2 {
                let s = _mm256_add_ps(
                    _mm256_add_ps(a[0][h], a[1][h]),
                    _mm256_add_ps(a[2][h], a[3][h]),
                );
                let mut s = _mm256_add_ps(s, _mm256_loadu_ps(bias.add(h * Y)));
                if relu {
                    s = _mm256_max_ps(s, _mm256_setzero_ps());
                }
                _mm256_storeu_ps(y.add(blk * LANES + h * Y), s);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{CaeConfig, Frames};

    #[test]
    fn chooser_follows_the_faster_way() {
        let ms = std::time::Duration::from_millis;
        let mut c = Chooser::new();
        let mut ways = Vec::new();
        // With the helper 1 ms, alone 2 ms: after trying both, it keeps the
        // helper and tries alone every EXPLORE-th epoch.
        for _ in 0..40 * EPOCH {
            let team = c.use_helper();
            ways.push(team);
            c.record(team, if team { ms(1) } else { ms(2) });
        }
        assert!(ways[..EPOCH].iter().all(|&t| t));
        assert!(ways[EPOCH..2 * EPOCH].iter().all(|&t| !t));
        let alone = ways.iter().filter(|&&t| !t).count();
        assert_eq!(alone, 3 * EPOCH, "epochs 1, 16 and 32 alone");
        assert!(c.prefer_helper);
        // Now alone is faster: the next exploration switches over.
        for _ in 0..20 * EPOCH {
            let team = c.use_helper();
            c.record(team, if team { ms(3) } else { ms(2) });
        }
        assert!(!c.prefer_helper);
        // Within 5% it does not switch back.
        for _ in 0..40 * EPOCH {
            let team = c.use_helper();
            c.record(team, if team { ms(196) / 100 } else { ms(2) });
        }
        assert!(!c.prefer_helper);
    }

    /// A 32 x 32 CAE with 5 features, small enough for many frames.
    fn small_cae(seed: u64) -> Cae {
        let config = CaeConfig {
            height: 32,
            width: 32,
            conv_channels: vec![16, 32, 8],
            hidden: 64,
            features: 5,
            ..CaeConfig::default()
        };
        Cae::new(config, seed).unwrap()
    }

    /// The shared stages under repetition: bit-identical to one thread,
    /// frame after frame.
    #[test]
    fn helper_results_are_bit_identical() {
        let cae = small_cae(2);
        let pixels: Vec<u8> = (0..4 * 32 * 32 * 3).map(|i| (i * 13 % 253) as u8).collect();
        let frames = Frames::new(&pixels, 32, 32, 3).unwrap();
        let mut alone = FrameEncoder::with_options(&cae, Isa::detect(), Sharing::Off).unwrap();
        let mut team = FrameEncoder::with_options(&cae, Isa::detect(), Sharing::All).unwrap();
        let (mut a, mut b) = ([0f32; 5], [0f32; 5]);
        for i in 0..400 {
            let f = frames.frame(i % 4).unwrap();
            alone.encode_rgb8(f, &mut a).unwrap();
            team.run(f, &mut b, true);
            assert_eq!(a, b, "frame {i}");
        }
    }

    /// A chunk that panics, on either thread, leaves an encoder that
    /// still gives the right features (no stale chunk of the broken frame
    /// runs on, no hang): the calling thread's panic reaches the caller
    /// only once the helper is out of the stage; the helper's makes the
    /// encoder redo the stage alone and stop sharing.
    #[test]
    fn a_panicking_chunk_leaves_a_working_encoder() {
        let cae = small_cae(3);
        let pixels: Vec<u8> = (0..3 * 32 * 32 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let frames = Frames::new(&pixels, 32, 32, 3).unwrap();
        let mut alone = FrameEncoder::with_options(&cae, Isa::detect(), Sharing::Off).unwrap();
        let want: Vec<[f32; 5]> = (0..3)
            .map(|i| {
                let mut a = [0f32; 5];
                alone.encode_rgb8(frames.frame(i).unwrap(), &mut a).unwrap();
                a
            })
            .collect();
        let mut caller_panics = 0;
        for round in 0..40u64 {
            let mut team = FrameEncoder::with_options(&cae, Isa::detect(), Sharing::All).unwrap();
            let stages = team.shared.plan.stages.len() as u64;
            let stage = round % stages;
            let chunk = round / stages % team.shared.plan.stages[stage as usize].chunks as u64;
            team.shared
                .panic_at
                .store((stage + 1) << 32 | chunk, Ordering::Relaxed);
            let mut b = [0f32; 5];
            let f = frames.frame(0).unwrap();
            let hit = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                team.run(f, &mut b, true);
            }));
            team.shared.panic_at.store(0, Ordering::Relaxed);
            match hit {
                Err(_) => {
                    // Withdrawn before the panic went on: the helper can
                    // claim nothing more of the broken frame.
                    let state = team.shared.state.load(Ordering::Acquire);
                    assert_eq!(state >> 32, 0, "round {round}: stage still published");
                    caller_panics += 1;
                }
                Ok(()) => {
                    // The helper took the chunk: the frame is still right.
                    assert!(team.shared.failed.load(Ordering::Acquire), "round {round}");
                    assert_eq!(b, want[0], "round {round}");
                }
            }
            for k in 0..30 {
                let i = k % 3;
                team.run(frames.frame(i).unwrap(), &mut b, true);
                assert_eq!(b, want[i], "round {round}, frame {k} after the panic");
            }
        }
        assert!(caller_panics > 0, "the calling thread never took the chunk");
    }

    /// Every kernel set, with and without the helper thread, against the
    /// model (the integration tests cover the default choice).
    #[test]
    fn every_kernel_set_matches_the_model() {
        for bn in [false, true] {
            let config = CaeConfig {
                height: 16,
                width: 24,
                conv_channels: vec![20, 5, 33],
                hidden: 19,
                features: 3,
                batch_norm: bn,
                ..CaeConfig::default()
            };
            let cae = Cae::new(config, 4).unwrap();
            let pixels: Vec<u8> = (0..2 * 16 * 24 * 3).map(|i| (i * 37 % 251) as u8).collect();
            let frames = Frames::new(&pixels, 16, 24, 3).unwrap();
            let want = cae.features(&frames, 2).unwrap();
            for isa in Isa::available() {
                for sharing in [Sharing::Off, Sharing::All] {
                    let mut enc = FrameEncoder::with_options(&cae, isa, sharing).unwrap();
                    assert_eq!(enc.helper.is_some(), sharing == Sharing::All);
                    for f in 0..2 {
                        let mut z = [0f32; 3];
                        enc.encode_rgb8(frames.frame(f).unwrap(), &mut z).unwrap();
                        for (a, b) in z.iter().zip(&want[f * 3..]) {
                            assert!((a - b).abs() <= 1e-5, "{isa:?} {sharing:?}: {a} vs {b}");
                        }
                    }
                }
            }
        }
    }
}
