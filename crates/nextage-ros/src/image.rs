//! A `sensor_msgs/Image` into the CAE's frame: check the encoding and size,
//! crop, box-filter down.

use controller::Image;

use crate::config::{CameraConfig, Crop};
use crate::error::Fault;

/// The checked, cropped and resized frame of one `sensor_msgs/Image`'s
/// fields.
///
/// # Errors
/// [`Fault::BadImage`] naming what does not fit the configuration: the
/// encoding, the size, a data length that does not match `step * height`,
/// or a crop outside the frame.
pub fn convert(
    config: &CameraConfig,
    encoding: &str,
    width: u32,
    height: u32,
    step: u32,
    data: &[u8],
) -> Result<Image, Fault> {
    if encoding != config.encoding {
        return Err(Fault::BadImage(format!(
            "encoding '{encoding}', expected '{}'",
            config.encoding
        )));
    }
    if let Some([ew, eh]) = config.expect_size {
        if (width, height) != (ew, eh) {
            return Err(Fault::BadImage(format!(
                "{width} x {height} pixels, expected {ew} x {eh}"
            )));
        }
    }
    if (step as u64) < width as u64 * 3 || data.len() as u64 != step as u64 * height as u64 {
        return Err(Fault::BadImage(format!(
            "{} bytes with step {step} for {width} x {height} pixels of 3 bytes",
            data.len()
        )));
    }
    let crop = config.crop.unwrap_or(Crop {
        x: 0,
        y: 0,
        width,
        height,
    });
    if crop.x + crop.width > width || crop.y + crop.height > height {
        return Err(Fault::BadImage(format!(
            "the crop {crop:?} does not fit in the {width} x {height} frame"
        )));
    }
    let [ow, oh] = config.output_size;
    if crop.width < ow || crop.height < oh {
        return Err(Fault::BadImage(format!(
            "the crop {} x {} is smaller than the output {ow} x {oh}",
            crop.width, crop.height
        )));
    }
    let bgr = encoding == "bgr8";
    let (ow, oh) = (ow as usize, oh as usize);
    let mut out = vec![0u8; ow * oh * 3];
    // Each output pixel averages the source pixels whose index falls in its
    // share of the crop (integer bounds: every source pixel counts once).
    let bounds = |n: usize, size: usize, k: usize| {
        (k * size / n, ((k + 1) * size / n).max(k * size / n + 1))
    };
    for oy in 0..oh {
        let (y0, y1) = bounds(oh, crop.height as usize, oy);
        for ox in 0..ow {
            let (x0, x1) = bounds(ow, crop.width as usize, ox);
            let mut sum = [0u32; 3];
            for y in y0..y1 {
                let row = (crop.y as usize + y) * step as usize;
                for x in x0..x1 {
                    let p = row + (crop.x as usize + x) * 3;
                    for (c, s) in sum.iter_mut().enumerate() {
                        *s += data[p + c] as u32;
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as u32;
            let o = (oy * ow + ox) * 3;
            for c in 0..3 {
                let src = if bgr { 2 - c } else { c };
                out[o + c] = ((sum[src] + n / 2) / n) as u8;
            }
        }
    }
    Image::new(ow, oh, out).map_err(|e| Fault::BadImage(e.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RosConfig;

    #[test]
    fn a_frame_of_the_output_size_passes_unchanged() {
        let c = RosConfig::sim().camera;
        let data: Vec<u8> = (0..112 * 112 * 3).map(|i| (i % 251) as u8).collect();
        let img = convert(&c, "rgb8", 112, 112, 336, &data).unwrap();
        assert_eq!(img.data, data);
    }

    #[test]
    fn the_real_camera_is_cropped_and_averaged() {
        let c = RosConfig::nextage_open().camera;
        // 800 x 600: the crop's left half dark, right half bright.
        let mut data = vec![0u8; 800 * 600 * 3];
        for y in 0..600 {
            for x in 400..800 {
                data[(y * 800 + x) * 3..][..3].copy_from_slice(&[200, 100, 50]);
            }
        }
        let img = convert(&c, "rgb8", 800, 600, 2400, &data).unwrap();
        assert_eq!((img.width, img.height), (112, 112));
        assert_eq!(&img.data[..3], &[0, 0, 0]);
        assert_eq!(&img.data[(111 * 112 + 111) * 3..], &[200, 100, 50]);
        let bgr = convert(
            &CameraConfig {
                encoding: "bgr8".into(),
                ..c.clone()
            },
            "bgr8",
            800,
            600,
            2400,
            &data,
        )
        .unwrap();
        assert_eq!(&bgr.data[(111 * 112 + 111) * 3..], &[50, 100, 200]);
    }

    #[test]
    fn wrong_encoding_size_and_length_are_named_faults() {
        let c = RosConfig::sim().camera;
        let data = vec![0u8; 112 * 112 * 3];
        let e = convert(&c, "mono8", 112, 112, 336, &data).unwrap_err();
        assert!(e.to_string().contains("encoding 'mono8'"), "{e}");
        let e = convert(&c, "rgb8", 100, 112, 300, &data[..100 * 112 * 3]).unwrap_err();
        assert!(e.to_string().contains("100 x 112"), "{e}");
        let e = convert(&c, "rgb8", 112, 112, 336, &data[1..]).unwrap_err();
        assert_eq!(e.name(), "bad_image");
    }
}
