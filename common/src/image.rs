//! The camera image's size (shared by the simulator that renders it and the data set that
//! stores it), and PNG output for images the tools write (camera frames, label images, grids).

use std::io::BufWriter;
use std::path::Path;

/// Image side, pixels (the paper's 128×128).
pub const IMAGE_SIZE: u32 = 128;
/// Bytes of one RGB image (3 channels).
pub const RGB_BYTES: usize = (IMAGE_SIZE * IMAGE_SIZE * 3) as usize;
/// Bytes of one label image.
pub const LABEL_BYTES: usize = (IMAGE_SIZE * IMAGE_SIZE) as usize;

/// Image output failures.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot write {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot encode {path}: {source}")]
    Encode {
        path: String,
        source: png::EncodingError,
    },
    #[error("{len} bytes is not a {width}×{height} RGB image")]
    Size { len: usize, width: u32, height: u32 },
}

/// Writes an 8-bit RGB image (rows top to bottom) as PNG.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), ImageError> {
    if rgb.len() != (width * height * 3) as usize {
        return Err(ImageError::Size {
            len: rgb.len(),
            width,
            height,
        });
    }
    let name = || path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| ImageError::Io {
        path: name(),
        source,
    })?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let encode = |source| ImageError::Encode {
        path: name(),
        source,
    };
    let mut writer = encoder.write_header().map_err(encode)?;
    writer.write_image_data(rgb).map_err(encode)?;
    writer.finish().map_err(encode)?;
    Ok(())
}

/// Images of the same height side by side, with a `gap` of white pixels between.
pub fn hstack(images: &[(&[u8], u32)], height: u32, gap: u32) -> (Vec<u8>, u32) {
    let width: u32 =
        images.iter().map(|(_, w)| *w).sum::<u32>() + gap * images.len().saturating_sub(1) as u32;
    let mut out = vec![255u8; (width * height * 3) as usize];
    let mut x0 = 0;
    for (img, w) in images {
        for y in 0..height {
            let src = &img[(y * w * 3) as usize..((y + 1) * w * 3) as usize];
            let at = ((y * width + x0) * 3) as usize;
            out[at..at + src.len()].copy_from_slice(src);
        }
        x0 += w + gap;
    }
    (out, width)
}

/// Images of the same width one above the other, with a `gap` of white rows between.
pub fn vstack(images: &[(&[u8], u32)], width: u32, gap: u32) -> (Vec<u8>, u32) {
    let mut out = Vec::new();
    let mut height = 0;
    for (k, (img, h)) in images.iter().enumerate() {
        if k > 0 {
            out.extend(std::iter::repeat_n(255u8, (gap * width * 3) as usize));
            height += gap;
        }
        out.extend_from_slice(img);
        height += h;
    }
    (out, height)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stacks_place_pixels() {
        let a = vec![1u8; 2 * 2 * 3];
        let b = vec![2u8; 2 * 2 * 3];
        let (h, w) = hstack(&[(&a, 2), (&b, 2)], 2, 1);
        assert_eq!(w, 5);
        assert_eq!(&h[0..3], &[1, 1, 1]);
        assert_eq!(&h[6..9], &[255, 255, 255]);
        assert_eq!(&h[9..12], &[2, 2, 2]);
        let (v, hh) = vstack(&[(&a, 2), (&b, 2)], 2, 1);
        assert_eq!(hh, 5);
        assert_eq!(v.len(), 5 * 2 * 3);
    }

    #[test]
    fn png_round_trip_size_checked() {
        let dir = std::env::temp_dir().join(format!("ld-png-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.png");
        write_rgb_png(&p, 2, 1, &[0, 0, 0, 255, 255, 255]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        assert!(write_rgb_png(&p, 2, 2, &[0; 3]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
