//! The on-disk dataset layout (SemanticKITTI's, plus object boxes and a class table):
//!
//! ```text
//! ROOT/classes.json                      label ids → name and group; the "unknown" prediction id
//! ROOT/sequences/NN/velodyne/NNNNNN.bin  float32 x, y, z, intensity (sensor frame)
//! ROOT/sequences/NN/labels/NNNNNN.label  uint32 per point: label id | instance id << 16
//! ROOT/sequences/NN/boxes/NNNNNN.txt     one object per line: instance label cx cy cz l w h yaw
//! ROOT/sequences/NN/poses.txt            KITTI 3×4 sensor-to-world matrix per sweep
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::io::{self, PointCloud};

/// What a label id stands for in evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Group {
    /// A known countable class (vehicle, pedestrian, motorbike).
    Thing,
    /// A known amorphous class (road).
    Stuff,
    /// An annotated object of no known class: evaluated as an unknown instance.
    Unknown,
    /// Everything else that is labelled but not an instance (buildings, vegetation, ...).
    Background,
    /// Ignored by evaluation.
    Void,
}

/// One label id of a dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelInfo {
    pub id: u32,
    pub name: String,
    pub group: Group,
}

/// The content of `classes.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassTable {
    /// The label id predictions use for "unknown".
    pub unknown_label_id: u32,
    pub labels: Vec<LabelInfo>,
}

impl ClassTable {
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let t: ClassTable = serde_json::from_str(&text)
            .map_err(|e| Error::bad_file(path, format!("not a class table: {e}")))?;
        let mut ids: Vec<u32> = t.labels.iter().map(|l| l.id).collect();
        ids.sort_unstable();
        if let Some(w) = ids.windows(2).find(|w| w[0] == w[1]) {
            return Err(Error::bad_file(
                path,
                format!("label id {} appears twice", w[0]),
            ));
        }
        if ids.iter().any(|&i| i > 0xFFFF) {
            return Err(Error::bad_file(path, "label ids must fit in 16 bits"));
        }
        Ok(t)
    }

    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let text = serde_json::to_string_pretty(self).expect("a class table serialises");
        std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
    }

    pub fn get(&self, id: u32) -> Option<&LabelInfo> {
        self.labels.iter().find(|l| l.id == id)
    }

    /// The group of a label id; ids missing from the table are void.
    pub fn group(&self, id: u32) -> Group {
        self.get(id).map_or(Group::Void, |l| l.group)
    }
}

/// An object's box in the sensor frame of its sweep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectBox {
    pub instance_id: u32,
    pub label_id: u32,
    pub center: [f32; 3],
    /// Length (along yaw), width, height.
    pub size: [f32; 3],
    pub yaw: f32,
}

pub fn write_boxes(path: impl AsRef<Path>, boxes: &[ObjectBox]) -> Result<()> {
    let path = path.as_ref();
    let mut s = String::new();
    for b in boxes {
        s.push_str(&format!(
            "{} {} {:.4} {:.4} {:.4} {:.4} {:.4} {:.4} {:.5}\n",
            b.instance_id,
            b.label_id,
            b.center[0],
            b.center[1],
            b.center[2],
            b.size[0],
            b.size[1],
            b.size[2],
            b.yaw
        ));
    }
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}

pub fn read_boxes(path: impl AsRef<Path>) -> Result<Vec<ObjectBox>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let t: Vec<&str> = line.split_whitespace().collect();
        if t.len() != 9 {
            return Err(Error::bad_file(
                path,
                format!(
                    "line {}: {} values, a box line has 9 (instance label cx cy cz l w h yaw)",
                    n + 1,
                    t.len()
                ),
            ));
        }
        let bad =
            |what: &str| Error::bad_file(path, format!("line {}: {what} is not a number", n + 1));
        let int = |i: usize| t[i].parse::<u32>().map_err(|_| bad(t[i]));
        let f = |i: usize| t[i].parse::<f32>().map_err(|_| bad(t[i]));
        out.push(ObjectBox {
            instance_id: int(0)?,
            label_id: int(1)?,
            center: [f(2)?, f(3)?, f(4)?],
            size: [f(5)?, f(6)?, f(7)?],
            yaw: f(8)?,
        });
    }
    Ok(out)
}

/// One sweep of a sequence, as read from disk.
#[derive(Clone, Debug)]
pub struct Frame {
    pub points: PointCloud,
    /// Packed labels, when the dataset has them.
    pub labels: Option<Vec<u32>>,
    pub pose: [f64; 16],
    pub boxes: Vec<ObjectBox>,
}

/// A dataset root in the layout above.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub classes: ClassTable,
    /// Sequence names ("00", "01", ...), sorted.
    pub sequences: Vec<String>,
}

impl Dataset {
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let classes = ClassTable::load(root.join("classes.json"))?;
        let seq_dir = root.join("sequences");
        let mut sequences: Vec<String> = std::fs::read_dir(&seq_dir)
            .map_err(|e| Error::io(&seq_dir, e))?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .filter_map(|e| e.file_name().into_string().ok())
            .collect();
        sequences.sort();
        Ok(Self {
            root,
            classes,
            sequences,
        })
    }

    pub fn sequence_dir(&self, seq: &str) -> PathBuf {
        self.root.join("sequences").join(seq)
    }

    /// What the split is, from the first lines of its README.md (a Sim4D split names its
    /// seed, size and regenerating command there), for the records of models made from it.
    pub fn spec(&self) -> Option<String> {
        let readme = std::fs::read_to_string(self.root.join("README.md")).ok()?;
        let spec = readme.lines().take(4).collect::<Vec<_>>().join(" ");
        Some(spec.trim().to_string())
    }

    pub fn velodyne_path(&self, seq: &str, i: usize) -> PathBuf {
        self.sequence_dir(seq)
            .join("velodyne")
            .join(format!("{i:06}.bin"))
    }

    pub fn label_path(&self, seq: &str, i: usize) -> PathBuf {
        self.sequence_dir(seq)
            .join("labels")
            .join(format!("{i:06}.label"))
    }

    pub fn boxes_path(&self, seq: &str, i: usize) -> PathBuf {
        self.sequence_dir(seq)
            .join("boxes")
            .join(format!("{i:06}.txt"))
    }

    /// The poses of a sequence: one per sweep.
    pub fn poses(&self, seq: &str) -> Result<Vec<[f64; 16]>> {
        io::read_poses(self.sequence_dir(seq).join("poses.txt"))
    }

    /// Number of sweeps of a sequence (its poses; every sweep must have its scan).
    pub fn num_frames(&self, seq: &str) -> Result<usize> {
        Ok(self.poses(seq)?.len())
    }

    /// Read sweep `i` of `seq`: its scan, its labels if present (checked against the scan's
    /// length), its pose and its boxes if present.
    pub fn frame(&self, seq: &str, i: usize) -> Result<Frame> {
        let poses = self.poses(seq)?;
        let pose = *poses.get(i).ok_or_else(|| {
            Error::InvalidArgument(format!(
                "sequence {seq} has {} sweeps, no sweep {i}",
                poses.len()
            ))
        })?;
        let points = io::read_kitti_bin(self.velodyne_path(seq, i))?;
        let lp = self.label_path(seq, i);
        let labels = if lp.exists() {
            Some(io::read_labels(&lp, Some(points.len()))?)
        } else {
            None
        };
        let bp = self.boxes_path(seq, i);
        let boxes = if bp.exists() {
            read_boxes(&bp)?
        } else {
            Vec::new()
        };
        Ok(Frame {
            points,
            labels,
            pose,
            boxes,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_round_trip_and_bad_lines_are_named() {
        let dir = std::env::temp_dir().join(format!("osis-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("b.txt");
        let b = ObjectBox {
            instance_id: 3,
            label_id: 100,
            center: [1.5, -2.25, -1.0],
            size: [0.5, 0.5, 0.75],
            yaw: 0.125,
        };
        write_boxes(&p, &[b, b]).unwrap();
        assert_eq!(read_boxes(&p).unwrap(), vec![b, b]);
        std::fs::write(&p, "1 2 3\n").unwrap();
        assert!(read_boxes(&p)
            .unwrap_err()
            .to_string()
            .contains("line 1: 3 values"));
    }
}
