//! BEV pictures, of a segmentation or of ground truth: black background, road dark grey, known
//! things in warm colours, unknown instances in cool colours.

use std::path::Path;

use osis::dataset::{ClassTable, Group};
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

/// Colour of a segmented point: road grey, known things warm, unknown instances cool,
/// unknown points outside any instance white; `None` for ignored points.
pub fn segmentation_colour(cfg: &ModelConfig, seg: &Segmentation, i: usize) -> Option<[u8; 3]> {
    let class = seg.class_ids[i];
    let inst = seg.instance_ids[i];
    if class == CLASS_IGNORED {
        None
    } else if inst != 0 {
        Some(instance_colour(inst, class == CLASS_UNKNOWN))
    } else if class == CLASS_UNKNOWN {
        Some([230, 230, 230])
    } else if cfg.classes[class as usize].kind == ClassKind::Stuff {
        Some([70, 70, 70])
    } else {
        Some([255, 0, 255])
    }
}

/// Colour of a ground-truth point by its group: stuff grey, background dim, void dark red,
/// known-thing instances warm, unknown instances cool (unannotated objects dim violet).
pub fn ground_truth_colour(table: &ClassTable, label: u32) -> [u8; 3] {
    let (id, inst) = osis::io::unpack_label(label);
    match (table.group(id), inst) {
        (Group::Thing, i) if i != 0 => instance_colour(i, false),
        (Group::Unknown, i) if i != 0 => instance_colour(i, true),
        (Group::Thing | Group::Unknown, _) => [160, 80, 200],
        (Group::Stuff, _) => [70, 70, 70],
        (Group::Background, _) => [40, 40, 48],
        (Group::Void, _) => [120, 0, 0],
    }
}

/// Write a BEV picture of the region of `cfg`: point i is drawn in `colour(i)` (None: skipped),
/// points with `on_top(i)` painted last so that objects stay visible over the ground.
pub fn write_bev(
    path: &Path,
    cfg: &ModelConfig,
    points: impl Iterator<Item = [f32; 3]>,
    colour: impl Fn(usize) -> Option<[u8; 3]>,
    on_top: impl Fn(usize) -> bool,
) -> osis::Result<()> {
    let (w, h) = (cfg.grid_w() * SCALE, cfg.grid_h() * SCALE);
    let mut img = vec![0u8; w * h * 3];
    let px = cfg.voxel_size / SCALE as f32;
    let mut order: Vec<(usize, [f32; 3])> = points.enumerate().collect();
    order.sort_by_key(|(i, _)| on_top(*i));
    for (i, p) in order {
        let Some(colour) = colour(i) else { continue };
        if !cfg.roi.contains(p) {
            continue;
        }
        let col = ((p[0] - cfg.roi.x[0]) / px) as usize;
        // +y up in the picture: row 0 is the far +y edge.
        let row = h - 1 - (((p[1] - cfg.roi.y[0]) / px) as usize).min(h - 1);
        if col < w {
            img[(row * w + col) * 3..][..3].copy_from_slice(&colour);
        }
    }
    write_rgb(path, w, h, &img)
}

/// Join PNG pictures of the same height left to right, with a 4-pixel grey gap.
pub fn side_by_side(parts: &[std::path::PathBuf], out: &Path) -> osis::Result<()> {
    let io = |p: &Path, e: String| Error::Io {
        path: p.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let mut images = Vec::new();
    for p in parts {
        let file = std::fs::File::open(p).map_err(|e| io(p, e.to_string()))?;
        let mut reader = png::Decoder::new(std::io::BufReader::new(file))
            .read_info()
            .map_err(|e| io(p, e.to_string()))?;
        let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
        let info = reader
            .next_frame(&mut buf)
            .map_err(|e| io(p, e.to_string()))?;
        buf.truncate(info.buffer_size());
        images.push((info.width as usize, info.height as usize, buf));
    }
    let gap = 4;
    let h = images.iter().map(|i| i.1).max().unwrap_or(0);
    let w = images.iter().map(|i| i.0).sum::<usize>() + gap * images.len().saturating_sub(1);
    let mut img = vec![90u8; w * h * 3];
    let mut x0 = 0;
    for (iw, ih, buf) in &images {
        for y in 0..*ih {
            img[(y * w + x0) * 3..][..iw * 3].copy_from_slice(&buf[y * iw * 3..][..iw * 3]);
        }
        x0 += iw + gap;
    }
    write_rgb(out, w, h, &img)
}

/// Write an 8-bit RGB image (`w × h × 3` bytes, row-major) as PNG.
fn write_rgb(path: &Path, w: usize, h: usize, img: &[u8]) -> osis::Result<()> {
    let io = |e: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let file = std::fs::File::create(path).map_err(|e| io(e.to_string()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()
        .map_err(|e| io(e.to_string()))?
        .write_image_data(img)
        .map_err(|e| io(e.to_string()))
}
