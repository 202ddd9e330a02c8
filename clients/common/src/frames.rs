//! Camera frames as image files: channels-first planes (the envs' `rgb`) to RGB pixels, and
//! those pixels as PNG images or looping GIF episodes.

use anyhow::Context;

/// 3×side×side channel planes to row-major RGB triples.
pub fn interleave(chw: &[u8], side: usize) -> Vec<u8> {
    let plane = side * side;
    (0..plane).flat_map(|i| [chw[i], chw[plane + i], chw[2 * plane + i]]).collect()
}

/// One RGB image (row-major triples, side×side) as PNG bytes.
pub fn png(rgb: &[u8], side: u32) -> anyhow::Result<Vec<u8>> {
    png_sized(rgb, (side, side))
}

/// One RGB image (row-major triples, width×height) as PNG bytes.
pub fn png_sized(rgb: &[u8], (width, height): (u32, u32)) -> anyhow::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().context("cannot encode the PNG")?;
    writer.write_image_data(rgb).context("cannot encode the PNG")?;
    writer.finish().context("cannot encode the PNG")?;
    Ok(bytes)
}

/// RGB frames (row-major triples, side×side each) as a looping GIF, each frame shown
/// `frame_delay` hundredths of a second.
pub fn gif(frames: &[Vec<u8>], side: u16, frame_delay: u16) -> anyhow::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    {
        let mut encoder = gif::Encoder::new(&mut bytes, side, side, &[])?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        for rgb in frames {
            let mut frame = gif::Frame::from_rgb_speed(side, side, rgb, 10);
            frame.delay = frame_delay;
            encoder.write_frame(&frame).context("cannot encode a GIF frame")?;
        }
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interleaves_planes_into_pixels() {
        assert_eq!(
            interleave(&[1, 2, 3, 4, 10, 20, 30, 40, 100, 200, 250, 255], 2),
            [1, 10, 100, 2, 20, 200, 3, 30, 250, 4, 40, 255]
        );
    }

    #[test]
    fn gifs_decode_to_their_frames() {
        let frames = vec![[255, 0, 0].repeat(4), [0, 0, 255].repeat(4)];
        let bytes = gif(&frames, 2, 8).unwrap();
        let mut options = gif::DecodeOptions::new();
        options.set_color_output(gif::ColorOutput::RGBA);
        let mut decoder = options.read_info(bytes.as_slice()).unwrap();
        let mut count = 0;
        while let Some(frame) = decoder.read_next_frame().unwrap() {
            assert_eq!((frame.width, frame.height, frame.delay), (2, 2, 8));
            assert_eq!(&frame.buffer[..3], &frames[count][..3]);
            count += 1;
        }
        assert_eq!(count, 2);
        assert!(png(&frames[0], 2).unwrap().starts_with(b"\x89PNG"));
    }
}
