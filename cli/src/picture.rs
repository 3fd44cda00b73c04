//! BEV pictures of a segmentation: black background, road in dark grey, known things in warm
//! colours, unknown instances in cool colours, unknown points outside any instance in white.

use std::path::Path;

use osis::{ClassKind, Error, ModelConfig, Segmentation, CLASS_IGNORED, CLASS_UNKNOWN};

/// Pixels per BEV cell of the input grid.
const SCALE: usize = 2;

fn hsv(h: f32, s: f32, v: f32) -> [u8; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    let (r, g, b) = match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

/// A colour per instance id that neighbours tell apart (golden-ratio hue steps).
fn instance_colour(id: u32, unknown: bool) -> [u8; 3] {
    let step = (id as f32 * 0.618_034).fract();
    if unknown {
        hsv(0.45 + 0.3 * step, 0.8, 1.0) // greens to blues
    } else {
        hsv(0.95 + 0.2 * step, 0.9, 1.0) // reds to yellows
    }
}

pub fn write_bev(
    path: &Path,
    cfg: &ModelConfig,
    points: impl Iterator<Item = [f32; 3]>,
    seg: &Segmentation,
) -> osis::Result<()> {
    let (w, h) = (cfg.grid_w() * SCALE, cfg.grid_h() * SCALE);
    let mut img = vec![0u8; w * h * 3];
    let px = cfg.voxel_size / SCALE as f32;
    let unknown_ids: std::collections::HashSet<u32> = seg
        .instances
        .iter()
        .filter(|i| i.is_unknown)
        .map(|i| i.id)
        .collect();
    // Draw ground first so that objects are painted over it.
    let mut order: Vec<(usize, [f32; 3])> = points.enumerate().collect();
    order.sort_by_key(|(i, _)| seg.instance_ids[*i] != 0);
    for (i, p) in order {
        let class = seg.class_ids[i];
        if class == CLASS_IGNORED {
            continue;
        }
        let inst = seg.instance_ids[i];
        let colour = if inst != 0 {
            instance_colour(inst, unknown_ids.contains(&inst))
        } else if class == CLASS_UNKNOWN {
            [230, 230, 230]
        } else if cfg.classes[class as usize].kind == ClassKind::Stuff {
            [70, 70, 70]
        } else {
            [255, 0, 255]
        };
        let col = ((p[0] - cfg.roi.x[0]) / px) as usize;
        // +y up in the picture: row 0 is the far +y edge.
        let row = h - 1 - (((p[1] - cfg.roi.y[0]) / px) as usize).min(h - 1);
        if col < w {
            img[(row * w + col) * 3..][..3].copy_from_slice(&colour);
        }
    }
    let file = std::fs::File::create(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let io_err = |e: png::EncodingError| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    };
    enc.write_header()
        .map_err(io_err)?
        .write_image_data(&img)
        .map_err(io_err)
}
