//! A decision drawn over its observation (the inference process's per-step PNG): the place
//! heatmap (softmax over the place cells) blended over the RGB in red, every keypoint as a
//! circle whose size and brightness grow with its pick probability, the chosen pick (green ring),
//! the chosen place (cross) and the transport between them. Plus a minimal PNG encoder (RGB8,
//! zlib through flate2): no image crate for one file format.

use crate::action_space::ActionSpace;
use std::io::Write;

pub const W: usize = 640;
pub const H: usize = 480;

/// Draws the overlay into `img` (640 × 480 RGB8, modified in place).
pub fn draw(img: &mut [u8], space: &ActionSpace, place_logits: &[f32], keypoint_uv: &[[f32; 2]], pick_probs: &[f32], pick: Option<usize>, place_uv: Option<[f64; 2]>) {
    if img.len() != W * H * 3 {
        return;
    }
    // Heatmap: probability per cell, normalised to its maximum.
    let m = place_logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if m.is_finite() && place_logits.len() == space.cell_count() {
        let (cw, s) = (space.cells[0] as usize, space.cell_px);
        for v in 0..H {
            let i = ((v as f64 + 0.5 - space.origin_px[1]) / s).floor();
            if i < 0.0 || i >= space.cells[1] as f64 {
                continue;
            }
            for u in 0..W {
                let j = ((u as f64 + 0.5 - space.origin_px[0]) / s).floor();
                if j < 0.0 || j >= cw as f64 {
                    continue;
                }
                let p = (place_logits[i as usize * cw + j as usize] - m).exp();
                let a = (0.75 * p).clamp(0.0, 0.75);
                let px = &mut img[(v * W + u) * 3..(v * W + u) * 3 + 3];
                px[0] = (px[0] as f32 * (1.0 - a) + 255.0 * a) as u8;
                px[1] = (px[1] as f32 * (1.0 - a)) as u8;
                px[2] = (px[2] as f32 * (1.0 - a)) as u8;
            }
        }
    }
    let pmax = pick_probs.iter().copied().fold(0.0f32, f32::max).max(1e-6);
    for (k, uv) in keypoint_uv.iter().enumerate() {
        let p = pick_probs.get(k).copied().unwrap_or(0.0) / pmax;
        let r = 3.0 + 7.0 * p as f64;
        let c = [(255.0 * p) as u8, (255.0 * p) as u8, 255];
        disc(img, uv[0] as f64, uv[1] as f64, r, c);
    }
    if let Some(k) = pick.and_then(|k| keypoint_uv.get(k)) {
        ring(img, k[0] as f64, k[1] as f64, 14.0, 2.5, [0, 255, 0]);
        if let Some(p) = place_uv {
            line(img, [k[0] as f64, k[1] as f64], p, [0, 255, 0]);
        }
    }
    if let Some(p) = place_uv {
        line(img, [p[0] - 10.0, p[1]], [p[0] + 10.0, p[1]], [255, 255, 0]);
        line(img, [p[0], p[1] - 10.0], [p[0], p[1] + 10.0], [255, 255, 0]);
    }
}

fn put(img: &mut [u8], u: i64, v: i64, c: [u8; 3]) {
    if (0..W as i64).contains(&u) && (0..H as i64).contains(&v) {
        let i = (v as usize * W + u as usize) * 3;
        img[i..i + 3].copy_from_slice(&c);
    }
}

fn disc(img: &mut [u8], u: f64, v: f64, r: f64, c: [u8; 3]) {
    let ri = r.ceil() as i64;
    for dv in -ri..=ri {
        for du in -ri..=ri {
            if ((du * du + dv * dv) as f64) <= r * r {
                put(img, u.round() as i64 + du, v.round() as i64 + dv, c);
            }
        }
    }
}

fn ring(img: &mut [u8], u: f64, v: f64, r: f64, w: f64, c: [u8; 3]) {
    let ri = (r + w).ceil() as i64;
    for dv in -ri..=ri {
        for du in -ri..=ri {
            let d = ((du * du + dv * dv) as f64).sqrt();
            if (d - r).abs() <= w / 2.0 {
                put(img, u.round() as i64 + du, v.round() as i64 + dv, c);
            }
        }
    }
}

fn line(img: &mut [u8], a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
    let n = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 4000);
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (u, v) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
        for o in [-1i64, 0, 1] {
            put(img, u.round() as i64 + o, v.round() as i64, c);
            put(img, u.round() as i64, v.round() as i64 + o, c);
        }
    }
}

fn crc32(data: &[u8], mut crc: u32) -> u32 {
    crc = !crc;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let crc = crc32(data, crc32(kind, 0));
    out.extend_from_slice(&crc.to_be_bytes());
}

/// PNG bytes of a `w` × `h` RGB8 image.
pub fn png(rgb: &[u8], w: usize, h: usize) -> std::io::Result<Vec<u8>> {
    if rgb.len() != w * h * 3 {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "image size"));
    }
    let mut raw = Vec::with_capacity(h * (w * 3 + 1));
    for row in rgb.chunks_exact(w * 3) {
        raw.push(0u8);
        raw.extend_from_slice(row);
    }
    let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    z.write_all(&raw)?;
    let idat = z.finish()?;
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::with_capacity(13);
    ihdr.extend_from_slice(&(w as u32).to_be_bytes());
    ihdr.extend_from_slice(&(h as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &idat);
    chunk(&mut out, b"IEND", &[]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_the_png_spec_check_value() {
        assert_eq!(crc32(b"123456789", 0), 0xCBF4_3926);
        assert_eq!(crc32(b"IEND", 0), 0xAE42_6082, "the IEND chunk's CRC every PNG ends with");
    }

    #[test]
    fn the_png_decodes_back_to_its_pixels() {
        let (w, h) = (5usize, 3usize);
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 256) as u8).collect();
        let p = png(&img, w, h).unwrap();
        assert_eq!(&p[..8], b"\x89PNG\r\n\x1a\n");
        // IDAT → zlib-inflated scanlines (filter byte 0 + row).
        let idat_len = u32::from_be_bytes([p[33], p[34], p[35], p[36]]) as usize;
        assert_eq!(&p[37..41], b"IDAT");
        let mut raw = Vec::new();
        std::io::Read::read_to_end(&mut flate2::read::ZlibDecoder::new(&p[41..41 + idat_len]), &mut raw).unwrap();
        let rows: Vec<u8> = raw.chunks_exact(w * 3 + 1).flat_map(|r| { assert_eq!(r[0], 0); r[1..].to_vec() }).collect();
        assert_eq!(rows, img);
        assert!(png(&img[1..], w, h).is_err());
    }

    #[test]
    fn the_overlay_marks_the_pick_and_the_hottest_place_cell() {
        let space = ActionSpace::from_config(&rt_config::PolicyConfig::default());
        let mut img = vec![0u8; W * H * 3];
        let mut logits = vec![-20.0f32; space.cell_count()];
        let hot = space.cell_of_pixel([400.0, 300.0]).unwrap();
        logits[space.cell_index(hot)] = 5.0;
        let kp = [[100.0f32, 100.0], [200.0, 50.0]];
        draw(&mut img, &space, &logits, &kp, &[0.9, 0.1], Some(0), Some([400.0, 300.0]));
        let at = |u: usize, v: usize| &img[(v * W + u) * 3..(v * W + u) * 3 + 3];
        assert!(at(401, 301)[0] > 150, "the hot cell is red: {:?}", at(401, 301));
        assert_eq!(at(10, 10), &[0, 0, 0], "a cold cell stays as it was");
        assert_eq!(at(100, 94)[2], 255, "the keypoint is drawn");
        assert_eq!(at(114, 100), &[0, 255, 0], "the chosen pick's ring");
    }
}
