//! Image format sniffing from magic bytes, and the picture size from the format's header.
//!
//! TFDS stores the source file's bytes as-is whatever `encodingFormat` says, so the bytes, not
//! the metadata, say what an image is. Only headers are read: decoding pixels is the flow
//! stage's job, not ingest's.

/// Encoded image formats flowret recognises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Jpeg,
    Png,
    /// Neither JPEG nor PNG: the bytes are kept, the size is unknown.
    Unknown,
}

impl ImageFormat {
    /// The value stored in the `format` field of an image column.
    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Jpeg => "jpeg",
            ImageFormat::Png => "png",
            ImageFormat::Unknown => "unknown",
        }
    }
}

/// What the header of an encoded image says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageHeader {
    pub format: ImageFormat,
    /// Height and width in pixels, when the header could be read.
    pub size: Option<(u32, u32)>,
}

const JPEG_MAGIC: [u8; 3] = [0xFF, 0xD8, 0xFF];
const PNG_MAGIC: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// Sniffs the format of `bytes` and reads its height and width from the header.
pub fn sniff(bytes: &[u8]) -> ImageHeader {
    if bytes.starts_with(&PNG_MAGIC) {
        // IHDR is the first chunk: length(4) type(4) width(4) height(4), big-endian.
        let size = (bytes.len() >= 24 && &bytes[12..16] == b"IHDR").then(|| {
            let w = u32::from_be_bytes(bytes[16..20].try_into().expect("4 bytes"));
            let h = u32::from_be_bytes(bytes[20..24].try_into().expect("4 bytes"));
            (h, w)
        });
        return ImageHeader {
            format: ImageFormat::Png,
            size,
        };
    }
    if bytes.starts_with(&JPEG_MAGIC) {
        return ImageHeader {
            format: ImageFormat::Jpeg,
            size: jpeg_size(bytes),
        };
    }
    ImageHeader {
        format: ImageFormat::Unknown,
        size: None,
    }
}

/// Walks JPEG marker segments up to the first start-of-frame and reads its size.
fn jpeg_size(b: &[u8]) -> Option<(u32, u32)> {
    let mut i = 2;
    while i + 4 <= b.len() {
        if b[i] != 0xFF {
            return None;
        }
        let marker = b[i + 1];
        // Fill bytes and standalone markers carry no length.
        if marker == 0xFF {
            i += 1;
            continue;
        }
        if marker == 0x01 || (0xD0..=0xD7).contains(&marker) {
            i += 2;
            continue;
        }
        let len = u16::from_be_bytes([b[i + 2], b[i + 3]]) as usize;
        // SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC).
        let is_sof = (0xC0..=0xCF).contains(&marker) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            if i + 9 > b.len() {
                return None;
            }
            let h = u16::from_be_bytes([b[i + 5], b[i + 6]]) as u32;
            let w = u16::from_be_bytes([b[i + 7], b[i + 8]]) as u32;
            return Some((h, w));
        }
        if marker == 0xDA || len < 2 {
            return None;
        }
        i += 2 + len;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn encode(format: image::ImageFormat, w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, format).unwrap();
        out.into_inner()
    }

    #[test]
    fn reads_size_of_real_encoder_output() {
        let jpeg = encode(image::ImageFormat::Jpeg, 37, 21);
        assert_eq!(
            sniff(&jpeg),
            ImageHeader {
                format: ImageFormat::Jpeg,
                size: Some((21, 37))
            }
        );
        let png = encode(image::ImageFormat::Png, 5, 9);
        assert_eq!(
            sniff(&png),
            ImageHeader {
                format: ImageFormat::Png,
                size: Some((9, 5))
            }
        );
        assert_eq!(sniff(b"GIF89a..").format, ImageFormat::Unknown);
        assert_eq!(sniff(&jpeg[..10]).size, None);
    }
}
