//! Frames of LeRobot's mp4 cameras, decoded by the `ffmpeg` command (Debian's `ffmpeg` package decodes the
//! AV1 LeRobot records with libdav1d). Spawning the command keeps libav's headers and bindings out of the build.

use std::path::Path;
use std::process::Command;

/// `frames` frames of `path` from time `from` (seconds) on, as CHW u8 frames of `h × w`, one after another.
pub(crate) fn decode(path: &Path, from: f64, frames: usize, fps: f64, h: usize, w: usize) -> Result<Vec<u8>, String> {
    // Half a frame early, so that a frame whose time stamp rounds just below `from` is not skipped; ffmpeg's
    // accurate seek then starts at the first frame at or after that time.
    let start = (from - 0.5 / fps).max(0.0);
    let output = Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-ss", &format!("{start:.6}"), "-i"])
        .arg(path)
        // passthrough: one output frame per decoded frame, none duplicated or dropped to fit a frame rate.
        .args(["-frames:v", &frames.to_string(), "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .output()
        .map_err(|e| format!("cannot run ffmpeg (install the ffmpeg package): {e}"))?;
    if !output.status.success() {
        return Err(format!("{}: ffmpeg failed: {}", path.display(), String::from_utf8_lossy(&output.stderr).trim()));
    }
    let frame = 3 * h * w;
    if output.stdout.len() != frames * frame {
        return Err(format!(
            "{}: ffmpeg gave {} bytes from {from} s, expected {frames} frames of 3×{h}×{w} ({} bytes): the video is shorter or of another size",
            path.display(),
            output.stdout.len(),
            frames * frame
        ));
    }
    let mut out = Vec::with_capacity(output.stdout.len());
    for rgb in output.stdout.chunks(frame) {
        for c in 0..3 {
            out.extend((0..h * w).map(|p| rgb[p * 3 + c]));
        }
    }
    Ok(out)
}
