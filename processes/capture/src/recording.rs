//! RGB-D recordings on disk (format: docs/recording-format.md).
//!
//! ```text
//! <dir>/recording.json        format, version, geometry, depth unit, intrinsics, frame count
//! <dir>/frames.jsonl          one line per frame: index, seq, t_capture_ns, t_device_ns, pose
//! <dir>/rgb/000000.npy        uint8  (480, 640, 3)
//! <dir>/depth/000000.npy      uint16 (480, 640), counts of depth_unit_m
//! ```
//! Everything is readable from Python with `json` and `numpy.load`.

use serde::{Deserialize, Serialize};
use shared_types::{CameraIntrinsics, FrameMeta, Pose, RgbdFrameV2, IMAGE_HEIGHT_PX, IMAGE_PIXELS, IMAGE_WIDTH_PX};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use thiserror::Error;

pub const FORMAT: &str = "robohitch-rgbd-recording";
pub const VERSION: u32 = 1;

#[derive(Debug, Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
    #[error(transparent)]
    Npy(#[from] hitch_npy::NpyError),
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsJson {
    pub fx_px: f32,
    pub fy_px: f32,
    pub cx_px: f32,
    pub cy_px: f32,
    pub distortion: [f32; 5],
    pub distortion_model: u32,
}

impl From<CameraIntrinsics> for IntrinsicsJson {
    fn from(k: CameraIntrinsics) -> Self {
        IntrinsicsJson {
            fx_px: k.fx_px,
            fy_px: k.fy_px,
            cx_px: k.cx_px,
            cy_px: k.cy_px,
            distortion: k.distortion,
            distortion_model: k.distortion_model,
        }
    }
}

impl From<&IntrinsicsJson> for CameraIntrinsics {
    fn from(k: &IntrinsicsJson) -> Self {
        CameraIntrinsics {
            fx_px: k.fx_px,
            fy_px: k.fy_px,
            cx_px: k.cx_px,
            cy_px: k.cy_px,
            distortion: k.distortion,
            distortion_model: k.distortion_model,
        }
    }
}

/// `recording.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub width_px: u32,
    pub height_px: u32,
    pub depth_unit_m: f32,
    pub intrinsics: IntrinsicsJson,
    pub frame_count: usize,
    /// Where the frames came from ("synthetic", "camera", "sim").
    pub source: String,
    /// Nominal frame period of the recording, ns.
    pub frame_period_ns: u64,
}

/// One line of `frames.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FrameEntry {
    pub index: usize,
    pub seq: u64,
    pub t_capture_ns: u64,
    pub t_device_ns: u64,
    pub pose_valid: bool,
    /// Row-major rotation base ← camera.
    pub rotation: [[f64; 3]; 3],
    pub translation_m: [f64; 3],
}

/// A recorded frame in memory.
#[derive(Debug, Clone)]
pub struct Frame {
    pub entry: FrameEntry,
    pub rgb: Vec<u8>,
    pub depth: Vec<u16>,
}

impl Frame {
    pub fn meta(&self, manifest: &Manifest) -> FrameMeta {
        FrameMeta {
            t_capture_ns: self.entry.t_capture_ns,
            t_device_ns: self.entry.t_device_ns,
            depth_unit_m: manifest.depth_unit_m,
            flags: if self.entry.pose_valid { RgbdFrameV2::FLAG_POSE_VALID } else { 0 },
            intrinsics: (&manifest.intrinsics).into(),
            base_from_camera: Pose { rotation: self.entry.rotation, translation_m: self.entry.translation_m },
        }
    }
}

fn rgb_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("rgb").join(format!("{i:06}.npy"))
}
fn depth_path(dir: &Path, i: usize) -> PathBuf {
    dir.join("depth").join(format!("{i:06}.npy"))
}

/// Writes a recording frame by frame; `finish` writes the manifest last, so a directory with a
/// manifest is always complete.
pub struct Writer {
    dir: PathBuf,
    frames: std::fs::File,
    count: usize,
    depth_unit_m: f32,
    intrinsics: Option<CameraIntrinsics>,
    source: String,
    frame_period_ns: u64,
}

impl Writer {
    pub fn create(dir: &Path, source: &str, frame_period_ns: u64) -> Result<Writer, RecordingError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| RecordingError::Io { path, source }
        };
        std::fs::create_dir_all(dir.join("rgb")).map_err(io(dir))?;
        std::fs::create_dir_all(dir.join("depth")).map_err(io(dir))?;
        let _ = std::fs::remove_file(dir.join("recording.json"));
        let frames_path = dir.join("frames.jsonl");
        let frames = std::fs::File::create(&frames_path).map_err(io(&frames_path))?;
        Ok(Writer {
            dir: dir.to_path_buf(),
            frames,
            count: 0,
            depth_unit_m: 0.0,
            intrinsics: None,
            source: source.to_string(),
            frame_period_ns,
        })
    }

    /// Appends one frame. All frames of a recording share intrinsics and depth unit.
    pub fn add(&mut self, seq: u64, meta: &FrameMeta, rgb: &[u8], depth: &[u16]) -> Result<(), RecordingError> {
        let bad = |detail: String| RecordingError::Invalid { path: self.dir.clone(), detail };
        if rgb.len() != IMAGE_PIXELS * 3 || depth.len() != IMAGE_PIXELS {
            return Err(bad(format!("frame {seq}: wrong buffer sizes {} / {}", rgb.len(), depth.len())));
        }
        match self.intrinsics {
            None => {
                self.intrinsics = Some(meta.intrinsics);
                self.depth_unit_m = meta.depth_unit_m;
            }
            Some(k) if k != meta.intrinsics || self.depth_unit_m != meta.depth_unit_m => {
                return Err(bad(format!("frame {seq}: intrinsics or depth unit changed mid-recording")));
            }
            Some(_) => {}
        }
        let i = self.count;
        hitch_npy::write::<u8>(&rgb_path(&self.dir, i), &[IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, 3], rgb)?;
        hitch_npy::write::<u16>(&depth_path(&self.dir, i), &[IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX], depth)?;
        let entry = FrameEntry {
            index: i,
            seq,
            t_capture_ns: meta.t_capture_ns,
            t_device_ns: meta.t_device_ns,
            pose_valid: meta.flags & RgbdFrameV2::FLAG_POSE_VALID != 0,
            rotation: meta.base_from_camera.rotation,
            translation_m: meta.base_from_camera.translation_m,
        };
        let line = serde_json::to_string(&entry).map_err(|e| bad(e.to_string()))?;
        let path = self.dir.join("frames.jsonl");
        writeln!(self.frames, "{line}").map_err(|source| RecordingError::Io { path, source })?;
        self.count += 1;
        Ok(())
    }

    pub fn finish(mut self) -> Result<Manifest, RecordingError> {
        let path = self.dir.join("recording.json");
        let intrinsics = self.intrinsics.ok_or_else(|| RecordingError::Invalid {
            path: self.dir.clone(),
            detail: "no frames were recorded".into(),
        })?;
        self.frames.flush().map_err(|source| RecordingError::Io { path: path.clone(), source })?;
        let m = Manifest {
            format: FORMAT.into(),
            version: VERSION,
            width_px: IMAGE_WIDTH_PX as u32,
            height_px: IMAGE_HEIGHT_PX as u32,
            depth_unit_m: self.depth_unit_m,
            intrinsics: intrinsics.into(),
            frame_count: self.count,
            source: self.source.clone(),
            frame_period_ns: self.frame_period_ns,
        };
        let text = serde_json::to_string_pretty(&m).map_err(|e| RecordingError::Invalid {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        std::fs::write(&path, text).map_err(|source| RecordingError::Io { path, source })?;
        Ok(m)
    }
}

/// Reads the manifest and checks format, version and geometry.
pub fn read_manifest(dir: &Path) -> Result<Manifest, RecordingError> {
    let path = dir.join("recording.json");
    let text = std::fs::read_to_string(&path).map_err(|source| RecordingError::Io { path: path.clone(), source })?;
    parse_manifest(&text, &path)
}

/// Parses and checks a manifest's text; `path` is only used in messages.
pub fn parse_manifest(text: &str, path: &Path) -> Result<Manifest, RecordingError> {
    let path = path.to_path_buf();
    let m: Manifest =
        serde_json::from_str(text).map_err(|e| RecordingError::Invalid { path: path.clone(), detail: e.to_string() })?;
    let bad = |detail: String| Err(RecordingError::Invalid { path: path.clone(), detail });
    if m.format != FORMAT {
        return bad(format!("format {:?} is not {FORMAT:?}", m.format));
    }
    if m.version != VERSION {
        return bad(format!("version {} is not supported (this build reads {VERSION})", m.version));
    }
    if m.width_px as usize != IMAGE_WIDTH_PX || m.height_px as usize != IMAGE_HEIGHT_PX {
        return bad(format!("{}×{} frames; the bus carries {IMAGE_WIDTH_PX}×{IMAGE_HEIGHT_PX}", m.width_px, m.height_px));
    }
    if !(m.depth_unit_m.is_finite() && m.depth_unit_m > 0.0 && CameraIntrinsics::from(&m.intrinsics).is_valid()) {
        return bad("depth unit or intrinsics are not valid".into());
    }
    if m.frame_count == 0 {
        return bad("no frames".into());
    }
    Ok(m)
}

/// One line of `frames.jsonl` (line number `n`, from 1, for messages).
pub fn parse_frame_line(line: &str, path: &Path, n: usize) -> Result<FrameEntry, RecordingError> {
    serde_json::from_str(line).map_err(|e| RecordingError::Invalid { path: path.to_path_buf(), detail: format!("line {n}: {e}") })
}

/// Loads a whole recording into memory (replay must not touch the disk per frame).
pub fn load(dir: &Path) -> Result<(Manifest, Vec<Frame>), RecordingError> {
    let manifest = read_manifest(dir)?;
    let path = dir.join("frames.jsonl");
    let file = std::fs::File::open(&path).map_err(|source| RecordingError::Io { path: path.clone(), source })?;
    // The count is the file's word: it sizes no allocation beyond what a replay plausibly holds.
    let mut frames = Vec::with_capacity(manifest.frame_count.min(4096));
    for (n, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| RecordingError::Io { path: path.clone(), source })?;
        if line.trim().is_empty() {
            continue;
        }
        let entry = parse_frame_line(&line, &path, n + 1)?;
        let rgb = hitch_npy::read::<u8>(&rgb_path(dir, entry.index))?;
        rgb.expect_shape(&rgb_path(dir, entry.index), &[Some(IMAGE_HEIGHT_PX), Some(IMAGE_WIDTH_PX), Some(3)])?;
        let depth = hitch_npy::read::<u16>(&depth_path(dir, entry.index))?;
        depth.expect_shape(&depth_path(dir, entry.index), &[Some(IMAGE_HEIGHT_PX), Some(IMAGE_WIDTH_PX)])?;
        frames.push(Frame { entry, rgb: rgb.data, depth: depth.data });
    }
    if frames.len() != manifest.frame_count {
        return Err(RecordingError::Invalid {
            path,
            detail: format!("{} frames listed, manifest says {}", frames.len(), manifest.frame_count),
        });
    }
    Ok((manifest, frames))
}
