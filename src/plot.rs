//! Figures for the examples: plotters on an in-memory bitmap, labelled with
//! the DejaVu Sans font that ships in `fixtures/fonts/` (so no system fonts
//! are needed), written to PNG atomically.
//!
//! plotters was chosen because it is pure Rust, draws to a pixel buffer
//! without a windowing system, and encodes PNG through the `image` crate.

use std::path::Path;
use std::sync::Once;

use anyhow::{Context, Result};
use plotters::prelude::*;

/// The font family name registered for the figures.
pub const FONT: &str = "sans-serif";

static FONT_BYTES: &[u8] = include_bytes!("../fixtures/fonts/DejaVuSans.ttf");

/// Registers the bundled font with plotters (idempotent).
pub fn init() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
            .unwrap_or_else(|_| panic!("the bundled DejaVu Sans font is a valid TrueType file"));
    });
}

/// A qualitative palette (Tableau 10) for series.
pub fn color(i: usize) -> RGBColor {
    const P: [(u8, u8, u8); 10] = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    let (r, g, b) = P[i % P.len()];
    RGBColor(r, g, b)
}

/// Draws into a `width x height` RGB buffer with `draw`, then writes it as a
/// PNG at `path` (through a temporary file and a rename).
pub fn png(
    path: &Path,
    width: u32,
    height: u32,
    draw: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    init();
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        draw(root.clone())?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    write_png(path, width, height, &buf)
}

/// Writes an RGB8 buffer as a PNG, atomically.
pub fn write_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<()> {
    let img = image::RgbImage::from_raw(width, height, rgb.to_vec())
        .context("buffer size does not match the image size")?;
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .context("encoding PNG")?;
    atomic_write(path, &bytes)
}

/// Writes bytes atomically (temporary file in the same directory, then
/// rename).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir)
        .with_context(|| format!("temporary file in {}", dir.display()))?;
    std::io::Write::write_all(&mut tmp, bytes)?;
    publishable(tmp.as_file())?;
    tmp.as_file().sync_all()?;
    tmp.persist(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Converts a plotters drawing error into `anyhow`.
pub fn err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing failed: {e:?}")
}

/// Temporary files are created private (0600); give the final file the
/// usual permissions of a newly created file (0644) before it replaces the
/// destination.
fn publishable(file: &std::fs::File) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    #[cfg(not(unix))]
    let _ = file;
    Ok(())
}

/// Writes an animated GIF (atomically) of RGB8 frames of `width x height`,
/// each scaled up `scale` times with its caption written in a white strip
/// below, shown for `delay_ms` each, looping.
///
/// # Errors
/// When a frame has the wrong length, or encoding or writing fails.
pub fn write_gif<'a>(
    path: &Path,
    width: u32,
    height: u32,
    scale: u32,
    delay_ms: u32,
    frames: impl IntoIterator<Item = (&'a [u8], String)>,
) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};
    let (w, h) = (width * scale, height * scale);
    let strip = 22u32;
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite)?;
        init();
        for (frame, caption) in frames {
            anyhow::ensure!(
                frame.len() == (width * height * 3) as usize,
                "a {width}x{height} RGB frame has {} bytes, got {}",
                width * height * 3,
                frame.len()
            );
            let mut rgb = vec![255u8; (w * (h + strip) * 3) as usize];
            for y in 0..h {
                for x in 0..w {
                    let s = ((y / scale * width + x / scale) * 3) as usize;
                    let d = ((y * w + x) * 3) as usize;
                    rgb[d..d + 3].copy_from_slice(&frame[s..s + 3]);
                }
            }
            {
                let root = BitMapBackend::with_buffer(&mut rgb, (w, h + strip)).into_drawing_area();
                root.draw(&Text::new(
                    caption,
                    (4, h as i32 + 3),
                    (FONT, 14).into_font().color(&BLACK),
                ))
                .map_err(err)?;
                root.present().map_err(err)?;
            }
            let mut rgba = RgbaImage::new(w, h + strip);
            for (p, c) in rgba.pixels_mut().zip(rgb.chunks_exact(3)) {
                *p = image::Rgba([c[0], c[1], c[2], 255]);
            }
            enc.encode_frame(Frame::from_parts(
                rgba,
                0,
                0,
                Delay::from_numer_denom_ms(delay_ms, 1),
            ))?;
        }
    }
    atomic_write(path, &bytes)
}
