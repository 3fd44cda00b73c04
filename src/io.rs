//! Readers and writers of the dataset formats the SDK meets: raw float32 point files (KITTI
//! `.bin`: x, y, z, reflectance; nuScenes `.pcd.bin`: x, y, z, intensity, ring), KITTI pose
//! files (one 3×4 row-major sensor-to-world matrix per line) and SemanticKITTI `.label` files
//! (uint32 per point: semantic label id in the low 16 bits, instance id in the high 16).

use std::path::Path;

use crate::error::{Error, Result};

/// A point cloud as read from disk: `stride` floats per point, x, y, z first.
#[derive(Clone, Debug, PartialEq)]
pub struct PointCloud {
    pub data: Vec<f32>,
    pub stride: usize,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.data.len() / self.stride
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn xyz(&self) -> impl Iterator<Item = [f32; 3]> + '_ {
        self.data
            .chunks_exact(self.stride)
            .map(|p| [p[0], p[1], p[2]])
    }
}

/// Floats per point of the raw formats.
pub const KITTI_STRIDE: usize = 4;
pub const NUSCENES_STRIDE: usize = 5;

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// Read a raw little-endian float32 file of `stride` floats per point.
pub fn read_raw_f32(path: impl AsRef<Path>, stride: usize) -> Result<PointCloud> {
    let path = path.as_ref();
    let bytes = read(path)?;
    let point = 4 * stride;
    if bytes.len() % point != 0 {
        return Err(Error::bad_file(
            path,
            format!(
                "{} bytes is not a whole number of {point}-byte points ({stride} float32 each); truncated, or not this format",
                bytes.len()
            ),
        ));
    }
    let data = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(PointCloud { data, stride })
}

/// KITTI velodyne `.bin`: x, y, z, reflectance.
pub fn read_kitti_bin(path: impl AsRef<Path>) -> Result<PointCloud> {
    read_raw_f32(path, KITTI_STRIDE)
}

/// nuScenes `.pcd.bin`: x, y, z, intensity, ring index.
pub fn read_nuscenes_bin(path: impl AsRef<Path>) -> Result<PointCloud> {
    read_raw_f32(path, NUSCENES_STRIDE)
}

/// Read a sweep by its file name: `*.pcd.bin` as nuScenes, any other `*.bin` as KITTI.
pub fn read_sweep(path: impl AsRef<Path>) -> Result<PointCloud> {
    let path = path.as_ref();
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if name.ends_with(".pcd.bin") {
        read_nuscenes_bin(path)
    } else if name.ends_with(".pcd") {
        read_pcd(path)
    } else if name.ends_with(".bin") {
        read_kitti_bin(path)
    } else {
        Err(Error::bad_file(
            path,
            "unknown point-cloud format: expected a KITTI `.bin`, a nuScenes `.pcd.bin` or a `.pcd`",
        ))
    }
}

/// Read a PCD file as PCL writes it (`DATA ascii`, `binary` or `binary_compressed`), into
/// x, y, z, intensity (stride 4; intensity 0 when the file has no `intensity` field).
pub fn read_pcd(path: impl AsRef<Path>) -> Result<PointCloud> {
    let path = path.as_ref();
    let bytes = read(path)?;
    parse_pcd(&bytes).map_err(|m| Error::bad_file(path, m))
}

struct PcdField {
    name: String,
    size: usize,
    kind: u8,
    count: usize,
}

fn parse_pcd(bytes: &[u8]) -> std::result::Result<PointCloud, String> {
    let mut fields: Vec<PcdField> = Vec::new();
    let (mut sizes, mut types, mut counts) = (Vec::new(), Vec::new(), Vec::new());
    let (mut width, mut height, mut points) = (None, 1usize, None);
    let mut pos = 0;
    let data_kind = loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .ok_or("header ends before its DATA line")?;
        let line = std::str::from_utf8(&bytes[pos..end]).map_err(|_| "header is not text")?;
        pos = end + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let key = it.next().unwrap_or("");
        let vals: Vec<&str> = it.collect();
        let nums = |v: &[&str]| -> std::result::Result<Vec<usize>, String> {
            v.iter()
                .map(|x| {
                    x.parse::<usize>()
                        .map_err(|_| format!("{key}: `{x}` is not a count"))
                })
                .collect()
        };
        match key {
            "FIELDS" => {
                fields = vals
                    .iter()
                    .map(|n| PcdField {
                        name: n.to_string(),
                        size: 4,
                        kind: b'F',
                        count: 1,
                    })
                    .collect()
            }
            "SIZE" => sizes = nums(&vals)?,
            "TYPE" => {
                types = vals
                    .iter()
                    .map(|t| t.as_bytes().first().copied().unwrap_or(b'?'))
                    .collect()
            }
            "COUNT" => counts = nums(&vals)?,
            "WIDTH" => width = nums(&vals)?.first().copied(),
            "HEIGHT" => height = nums(&vals)?.first().copied().unwrap_or(1),
            "POINTS" => points = nums(&vals)?.first().copied(),
            "DATA" => break vals.first().copied().unwrap_or("").to_string(),
            _ => {} // VERSION, VIEWPOINT
        }
    };
    if fields.is_empty() {
        return Err("no FIELDS line".into());
    }
    for (name, list) in [("SIZE", sizes.len()), ("TYPE", types.len())] {
        if list != fields.len() {
            return Err(format!(
                "{name} has {list} entries for {} fields",
                fields.len()
            ));
        }
    }
    if !counts.is_empty() && counts.len() != fields.len() {
        return Err(format!(
            "COUNT has {} entries for {} fields",
            counts.len(),
            fields.len()
        ));
    }
    for (i, f) in fields.iter_mut().enumerate() {
        f.size = sizes[i];
        f.kind = types[i];
        f.count = counts.get(i).copied().unwrap_or(1);
        let ok = matches!(
            (f.kind, f.size),
            (b'F', 4 | 8) | (b'U' | b'I', 1 | 2 | 4 | 8)
        );
        if !ok {
            return Err(format!(
                "field `{}` has unsupported TYPE {} SIZE {}",
                f.name, f.kind as char, f.size
            ));
        }
    }
    let n = points
        .or(width.map(|w| w * height))
        .ok_or("no POINTS or WIDTH line")?;
    let col = |name: &str| fields.iter().position(|f| f.name == name);
    let (ix, iy, iz) = match (col("x"), col("y"), col("z")) {
        (Some(x), Some(y), Some(z)) => (x, y, z),
        _ => return Err("fields x, y and z are required".into()),
    };
    let ii = col("intensity").or_else(|| col("i"));
    let value = |f: &PcdField, b: &[u8]| -> f32 {
        match (f.kind, f.size) {
            (b'F', 4) => f32::from_le_bytes(b[..4].try_into().unwrap()),
            (b'F', 8) => f64::from_le_bytes(b[..8].try_into().unwrap()) as f32,
            (b'U', 1) => b[0] as f32,
            (b'U', 2) => u16::from_le_bytes(b[..2].try_into().unwrap()) as f32,
            (b'U', 4) => u32::from_le_bytes(b[..4].try_into().unwrap()) as f32,
            (b'U', _) => u64::from_le_bytes(b[..8].try_into().unwrap()) as f32,
            (_, 1) => b[0] as i8 as f32,
            (_, 2) => i16::from_le_bytes(b[..2].try_into().unwrap()) as f32,
            (_, 4) => i32::from_le_bytes(b[..4].try_into().unwrap()) as f32,
            _ => i64::from_le_bytes(b[..8].try_into().unwrap()) as f32,
        }
    };
    let pick = |get: &dyn Fn(usize) -> f32| -> [f32; 4] {
        [get(ix), get(iy), get(iz), ii.map_or(0.0, get)]
    };
    let mut data = Vec::with_capacity(n * 4);
    let body = &bytes[pos..];
    match data_kind.as_str() {
        "ascii" => {
            let text = std::str::from_utf8(body).map_err(|_| "ascii data is not text")?;
            // Offsets of each field's first value within a line's tokens.
            let mut first = Vec::with_capacity(fields.len());
            let mut k = 0;
            for f in &fields {
                first.push(k);
                k += f.count;
            }
            let mut rows = 0;
            for (ln, line) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
                let tok: Vec<&str> = line.split_whitespace().collect();
                if tok.len() != k {
                    return Err(format!(
                        "data line {}: {} values, expected {k}",
                        ln + 1,
                        tok.len()
                    ));
                }
                let parsed: std::result::Result<Vec<f32>, String> = [ix, iy, iz]
                    .iter()
                    .chain(ii.iter())
                    .map(|&f| {
                        tok[first[f]].parse::<f32>().map_err(|_| {
                            format!("data line {}: `{}` is not a number", ln + 1, tok[first[f]])
                        })
                    })
                    .collect();
                let v = parsed?;
                data.extend_from_slice(&[v[0], v[1], v[2], v.get(3).copied().unwrap_or(0.0)]);
                rows += 1;
            }
            if rows != n {
                return Err(format!("{rows} data lines for POINTS {n}"));
            }
        }
        "binary" => {
            let rec: usize = fields.iter().map(|f| f.size * f.count).sum();
            let mut off = Vec::with_capacity(fields.len());
            let mut o = 0;
            for f in &fields {
                off.push(o);
                o += f.size * f.count;
            }
            if body.len() < n * rec {
                return Err(format!(
                    "binary data has {} bytes, {n} points of {rec} bytes need {}; truncated",
                    body.len(),
                    n * rec
                ));
            }
            for r in body[..n * rec].chunks_exact(rec) {
                data.extend_from_slice(&pick(&|f| value(&fields[f], &r[off[f]..])));
            }
        }
        "binary_compressed" => {
            if body.len() < 8 {
                return Err("binary_compressed data is missing its sizes".into());
            }
            let csize = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
            let usize_ = u32::from_le_bytes(body[4..8].try_into().unwrap()) as usize;
            let comp = body
                .get(8..8 + csize)
                .ok_or("binary_compressed data is truncated")?;
            let raw = lzf_decompress(comp, usize_)?;
            // Column-major: all values of field 0, then of field 1, ...
            let mut start = Vec::with_capacity(fields.len());
            let mut o = 0;
            for f in &fields {
                start.push(o);
                o += f.size * f.count * n;
            }
            if raw.len() < o {
                return Err(format!(
                    "decompressed data has {} bytes, expected {o}",
                    raw.len()
                ));
            }
            for p in 0..n {
                data.extend_from_slice(&pick(&|f| {
                    let fl = &fields[f];
                    value(fl, &raw[start[f] + p * fl.size * fl.count..])
                }));
            }
        }
        other => {
            return Err(format!(
                "DATA `{other}` is not ascii, binary or binary_compressed"
            ))
        }
    }
    Ok(PointCloud { data, stride: 4 })
}

/// LZF decompression (liblzf's format, as PCL's binary_compressed uses).
fn lzf_decompress(input: &[u8], out_len: usize) -> std::result::Result<Vec<u8>, String> {
    let corrupt = || "binary_compressed data is corrupt (bad LZF stream)".to_string();
    let mut out = Vec::with_capacity(out_len);
    let mut ip = 0;
    while ip < input.len() {
        let ctrl = input[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            let run = input.get(ip..ip + ctrl + 1).ok_or_else(corrupt)?;
            out.extend_from_slice(run);
            ip += ctrl + 1;
        } else {
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *input.get(ip).ok_or_else(corrupt)? as usize;
                ip += 1;
            }
            let back = ((ctrl & 0x1f) << 8) + *input.get(ip).ok_or_else(corrupt)? as usize + 1;
            ip += 1;
            let from = out.len().checked_sub(back).ok_or_else(corrupt)?;
            for k in 0..len + 2 {
                let b = out[from + k];
                out.push(b);
            }
        }
        if out.len() > out_len {
            return Err(corrupt());
        }
    }
    if out.len() != out_len {
        return Err(format!(
            "LZF stream gives {} bytes, header says {out_len}",
            out.len()
        ));
    }
    Ok(out)
}

/// Write a raw float32 point file.
pub fn write_raw_f32(path: impl AsRef<Path>, cloud: &PointCloud) -> Result<()> {
    let path = path.as_ref();
    let bytes: Vec<u8> = cloud.data.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Read a KITTI poses file: per line 12 numbers, the top 3×4 of a row-major sensor-to-world
/// matrix. Returns full 4×4 matrices (row-major, 16 values).
pub fn read_poses(path: impl AsRef<Path>) -> Result<Vec<[f64; 16]>> {
    let path = path.as_ref();
    let text = String::from_utf8(read(path)?)
        .map_err(|_| Error::bad_file(path, "poses file is not UTF-8 text"))?;
    let mut poses = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let vals: Vec<f64> = line
            .split_whitespace()
            .map(|t| {
                t.parse::<f64>().map_err(|_| {
                    Error::bad_file(path, format!("line {}: `{t}` is not a number", n + 1))
                })
            })
            .collect::<Result<_>>()?;
        if vals.len() != 12 {
            return Err(Error::bad_file(
                path,
                format!(
                    "line {}: {} values, a KITTI pose line has 12 (3×4 row-major)",
                    n + 1,
                    vals.len()
                ),
            ));
        }
        let mut m = [0.0; 16];
        m[..12].copy_from_slice(&vals);
        m[15] = 1.0;
        poses.push(m);
    }
    Ok(poses)
}

/// Write a KITTI poses file (the top 3×4 of each matrix).
pub fn write_poses(path: impl AsRef<Path>, poses: &[[f64; 16]]) -> Result<()> {
    let path = path.as_ref();
    let mut s = String::new();
    for m in poses {
        let row: Vec<String> = m[..12].iter().map(|v| format!("{v:.9e}")).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

/// Pack a semantic label id and an instance id the SemanticKITTI way.
pub fn pack_label(semantic: u32, instance: u32) -> Result<u32> {
    if semantic > 0xFFFF || instance > 0xFFFF {
        return Err(Error::InvalidArgument(format!(
            "label {semantic} / instance {instance} do not fit 16 bits each"
        )));
    }
    Ok(semantic | (instance << 16))
}

/// Split a packed label into (semantic label id, instance id).
pub fn unpack_label(v: u32) -> (u32, u32) {
    (v & 0xFFFF, v >> 16)
}

/// Write a `.label` file.
pub fn write_labels(path: impl AsRef<Path>, labels: &[u32]) -> Result<()> {
    let path = path.as_ref();
    let bytes: Vec<u8> = labels.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// Read a `.label` file; with `expected_points`, its length must match the scan's.
pub fn read_labels(path: impl AsRef<Path>, expected_points: Option<usize>) -> Result<Vec<u32>> {
    let path = path.as_ref();
    let bytes = read(path)?;
    if bytes.len() % 4 != 0 {
        return Err(Error::bad_file(
            path,
            format!(
                "{} bytes is not a whole number of uint32 labels",
                bytes.len()
            ),
        ));
    }
    let labels: Vec<u32> = bytes
        .chunks_exact(4)
        .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(n) = expected_points {
        if labels.len() != n {
            return Err(Error::bad_file(
                path,
                format!("{} labels for a scan of {n} points", labels.len()),
            ));
        }
    }
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("osis-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn raw_files_round_trip_and_truncation_is_caught() {
        let p = tmp("a.bin");
        let cloud = PointCloud {
            data: vec![1.0, 2.0, 3.0, 0.5, 4.0, 5.0, 6.0, 0.25],
            stride: 4,
        };
        write_raw_f32(&p, &cloud).unwrap();
        assert_eq!(read_sweep(&p).unwrap(), cloud);
        std::fs::write(&p, [0u8; 20]).unwrap();
        let e = read_kitti_bin(&p).unwrap_err().to_string();
        assert!(
            e.contains("20 bytes is not a whole number of 16-byte points"),
            "{e}"
        );
    }

    #[test]
    fn pcd_ascii_binary_and_compressed() {
        let head = |data: &str, n: usize| {
            format!("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")
        };
        let want = vec![1.0, 2.0, 3.0, 0.5, -4.0, 5.5, 6.0, 9.0];
        let p = tmp("a.pcd");
        std::fs::write(&p, head("ascii", 2) + "1 2 3 0.5 7\n-4 5.5 6 9 8\n").unwrap();
        assert_eq!(read_sweep(&p).unwrap().data, want);
        let mut bin = head("binary", 2).into_bytes();
        for (i, v) in want.chunks(4).enumerate() {
            for x in v {
                bin.extend(x.to_le_bytes());
            }
            bin.extend((i as u16).to_le_bytes());
        }
        std::fs::write(&p, &bin).unwrap();
        assert_eq!(read_pcd(&p).unwrap().data, want);
        std::fs::write(&p, &bin[..bin.len() - 3]).unwrap();
        assert!(read_pcd(&p).unwrap_err().to_string().contains("truncated"));
        // binary_compressed: column-major fields, LZF literal runs plus one back-reference.
        let mut raw = Vec::new();
        for f in 0..4 {
            for p in 0..2 {
                raw.extend(want[p * 4 + f].to_le_bytes());
            }
        }
        raw.extend([0u8, 0, 0, 0]); // ring: 0, 0
        let mut lzf = vec![31u8];
        lzf.extend(&raw[..32]);
        lzf.extend([0u8, raw[32]]); // one literal zero byte
        lzf.extend([1u8 << 5, 0]); // back-reference: 1 + 2 bytes from 1 back, three more zeros
        let mut body = head("binary_compressed", 2).into_bytes();
        body.extend((lzf.len() as u32).to_le_bytes());
        body.extend((raw.len() as u32).to_le_bytes());
        body.extend(&lzf);
        std::fs::write(&p, &body).unwrap();
        assert_eq!(read_pcd(&p).unwrap().data, want);
        std::fs::write(&p, head("ascii", 2) + "1 2 3\n").unwrap();
        assert!(read_pcd(&p)
            .unwrap_err()
            .to_string()
            .contains("data line 1: 3 values, expected 5"));
    }

    #[test]
    fn poses_and_labels() {
        let p = tmp("poses.txt");
        let m = [
            1.0, 0.0, 0.0, 5.0, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0,
        ];
        write_poses(&p, &[m, m]).unwrap();
        assert_eq!(read_poses(&p).unwrap(), vec![m, m]);
        std::fs::write(&p, "1 0 0 0 1 0 0 0 1\n").unwrap();
        let e = read_poses(&p).unwrap_err().to_string();
        assert!(e.contains("line 1: 9 values"), "{e}");

        let l = tmp("x.label");
        let packed = pack_label(10, 3).unwrap();
        assert_eq!(unpack_label(packed), (10, 3));
        write_labels(&l, &[packed, 255]).unwrap();
        assert_eq!(read_labels(&l, Some(2)).unwrap(), vec![packed, 255]);
        let e = read_labels(&l, Some(3)).unwrap_err().to_string();
        assert!(e.contains("2 labels for a scan of 3 points"), "{e}");
    }
}
