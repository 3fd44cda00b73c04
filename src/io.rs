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
    } else if name.ends_with(".bin") {
        read_kitti_bin(path)
    } else {
        Err(Error::bad_file(
            path,
            "unknown point-cloud format: expected a KITTI `.bin` or a nuScenes `.pcd.bin`",
        ))
    }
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
