//! The loss-curve PNG: every column of the training CSV against the step, log-scaled, one colour
//! per term (total white, det_cls red, det_iou orange, det_rot yellow, emb_ce cyan, emb_disc
//! violet), on a grid of decades.

use std::path::Path;

use osis::{Error, Result};

const COLOURS: [[u8; 3]; 6] = [
    [255, 255, 255],
    [230, 60, 60],
    [240, 150, 40],
    [230, 220, 60],
    [60, 200, 230],
    [170, 100, 230],
];

pub fn loss_curve(csv: &Path, png_path: &Path) -> Result<()> {
    let text = std::fs::read_to_string(csv).map_err(|e| Error::Io {
        path: csv.to_path_buf(),
        source: e,
    })?;
    // Columns: step, lr, total, five terms, seconds.
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').map(|v| v.parse().ok()).collect())
        .collect();
    let (w, h, margin) = (800usize, 500usize, 30usize);
    let mut img = vec![16u8; w * h * 3];
    if rows.len() >= 2 {
        let series: Vec<Vec<(f64, f64)>> = (2..8)
            .map(|c| {
                rows.iter()
                    .filter(|r| r[c] > 0.0)
                    .map(|r| (r[0], r[c].log10()))
                    .collect()
            })
            .collect();
        let ys = series.iter().flatten().map(|p| p.1);
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        let (lo, hi) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
        let (x0, x1) = (rows[0][0], rows[rows.len() - 1][0].max(rows[0][0] + 1.0));
        let px = |x: f64| margin + ((x - x0) / (x1 - x0) * (w - 2 * margin) as f64) as usize;
        let py = |y: f64| h - margin - ((y - lo) / (hi - lo) * (h - 2 * margin) as f64) as usize;
        let mut put = |x: usize, y: usize, c: [u8; 3]| {
            if x < w && y < h {
                img[(y * w + x) * 3..][..3].copy_from_slice(&c);
            }
        };
        for d in lo as i64..=hi as i64 {
            let y = py(d as f64);
            for x in margin..w - margin {
                put(x, y, [50, 50, 50]);
            }
        }
        for y in margin..h - margin {
            put(margin, y, [90, 90, 90]);
        }
        for (s, c) in series.iter().zip(COLOURS).rev() {
            for pair in s.windows(2) {
                let (a, b) = (
                    (px(pair[0].0) as f64, py(pair[0].1) as f64),
                    (px(pair[1].0) as f64, py(pair[1].1) as f64),
                );
                let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1.0) as usize;
                for k in 0..=n {
                    let f = k as f64 / n as f64;
                    put(
                        (a.0 + f * (b.0 - a.0)) as usize,
                        (a.1 + f * (b.1 - a.1)) as usize,
                        c,
                    );
                }
            }
        }
    }
    let file = std::fs::File::create(png_path).map_err(|e| Error::Io {
        path: png_path.to_path_buf(),
        source: e,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let io = |e: png::EncodingError| Error::Io {
        path: png_path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };
    enc.write_header()
        .map_err(io)?
        .write_image_data(&img)
        .map_err(io)
}
