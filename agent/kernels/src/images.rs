//! Image kernels on uint8 pixels: scaled channels-last values for the encoder, and the
//! random-shift crops of the replay's augmentation.

use crate::parallel::{parallel_parts, Shared, PARALLEL_MIN};

/// Images of `[c, h, w]` bytes (channels first) mapped through `table` into `out` as images of
/// `[h, w, c]` (channels last), per image in parallel when the work is large.
///
/// # Panics
/// If `bytes` is not a whole number of images or `out` is not as long.
pub fn channels_last<T: Copy + Send + Sync>(
    bytes: &[u8],
    out: &mut [T],
    table: &[T; 256],
    [c, h, w]: [usize; 3],
) {
    let image = c * h * w;
    assert!(
        image > 0 && bytes.len().is_multiple_of(image) && out.len() == bytes.len(),
        "channels_last: {} bytes and {} outputs for images of {c}×{h}×{w}",
        bytes.len(),
        out.len()
    );
    let out = Shared::new(out);
    parallel_parts(bytes.len() / image, 1, bytes.len() >= PARALLEL_MIN, &|images| {
        for i in images {
            // SAFETY: each part writes its own images.
            let target = unsafe { out.part(i * image..(i + 1) * image) };
            let source = &bytes[i * image..(i + 1) * image];
            for (pixel, values) in target.chunks_exact_mut(c).enumerate() {
                for (channel, value) in values.iter_mut().enumerate() {
                    *value = table[source[channel * h * w + pixel] as usize];
                }
            }
        }
    });
}

/// Images of `[c, h, w]` bytes shifted by `shifts` (rows, columns; one per image) into `out`:
/// output pixel (y, x) of image i is input pixel (y + dy, x + dx), clamped to the image (the
/// original's replicate-padded random crop).
///
/// # Panics
/// If the slices do not hold one image per shift.
pub fn shift_images(input: &[u8], out: &mut [u8], [c, h, w]: [usize; 3], shifts: &[(i64, i64)]) {
    let plane = h * w;
    assert!(
        input.len() == shifts.len() * c * plane && out.len() == input.len(),
        "shift_images: {} bytes in, {} out, for {} images of {c}×{h}×{w}",
        input.len(),
        out.len(),
        shifts.len()
    );
    for (i, &(dy, dx)) in shifts.iter().enumerate() {
        let image = i * c * plane..(i + 1) * c * plane;
        let (source, target) = (&input[image.clone()], &mut out[image]);
        // Columns x with 0 ≤ x + dx < w come from the source row's [x + dx]; the others repeat
        // the row's first or last pixel.
        let first = (-dx).clamp(0, w as i64) as usize;
        let end = (w as i64 - dx).clamp(0, w as i64) as usize;
        for (row, target_row) in target.chunks_exact_mut(w).enumerate() {
            let (channel, y) = (row / h, row % h);
            let source_y = (y as i64 + dy).clamp(0, h as i64 - 1) as usize;
            let source_row = &source[channel * plane + source_y * w..][..w];
            if first < end {
                let from = (first as i64 + dx) as usize;
                target_row[first..end].copy_from_slice(&source_row[from..from + end - first]);
            }
            target_row[..first].fill(source_row[0]);
            target_row[end..].fill(source_row[w - 1]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_last_moves_each_channel_behind_its_pixel() {
        let bytes: Vec<u8> = (0..2 * 3 * 2 * 2).map(|i| i as u8).collect();
        let table: [u16; 256] = std::array::from_fn(|i| 1000 + i as u16);
        let mut out = vec![0u16; bytes.len()];
        channels_last(&bytes, &mut out, &table, [3, 2, 2]);
        // Image 0, pixel 1: channels 0, 1, 2 at bytes 1, 5, 9.
        assert_eq!(&out[3..6], &[1001, 1005, 1009]);
        // Image 1, pixel 0: bytes 12, 16, 20.
        assert_eq!(&out[12..15], &[1012, 1016, 1020]);
    }

    #[test]
    fn a_shift_replicates_the_edge() {
        let input: Vec<u8> = (0..9).collect(); // one 1×3×3 image
        let mut out = vec![0u8; 9];
        shift_images(&input, &mut out, [1, 3, 3], &[(1, -1)]);
        assert_eq!(out, [3, 3, 4, 6, 6, 7, 6, 6, 7]);
    }
}
