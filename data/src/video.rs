//! Frames of LeRobot's mp4 cameras, decoded by the `ffmpeg` command (Debian's `ffmpeg` package decodes the
//! AV1 LeRobot records with libdav1d). Spawning the command keeps libav's headers and bindings out of the build.

use std::path::Path;
use std::process::Command;

/// `frames` frames of episode `episode`'s `camera`, whose video is at `path`, from time `from` (seconds) on.
pub(crate) struct Clip<'a> {
    pub episode: usize,
    pub camera: &'a str,
    pub path: &'a Path,
    pub from: f64,
    pub frames: usize,
}

/// The frames of every clip (all `h × w`), as CHW u8 frames one after another, a vector per clip. One
/// ffmpeg process decodes them all: starting one costs ≈ 0.16 s of CPU on a Zen 1 core, three times what
/// decoding a 480×640 frame does, so a batch's clips share it.
pub(crate) fn decode(clips: &[Clip], fps: f64, h: usize, w: usize) -> Result<Vec<Vec<u8>>, String> {
    // A clip of no frames needs no decoding (and `trim=end_frame=0` would mean no end).
    let decoded: Vec<&Clip> = clips.iter().filter(|c| c.frames > 0).collect();
    if decoded.is_empty() {
        return Ok(clips.iter().map(|_| Vec::new()).collect());
    }
    let mut command = Command::new("ffmpeg");
    command.args(["-nostdin", "-loglevel", "error"]);
    for clip in &decoded {
        if decoded.len() > 1 {
            // The sampler runs a process per core: one decoding thread per clip keeps them from oversubscribing.
            command.args(["-threads", "1"]);
        }
        // Half a frame early, so that a frame whose time stamp rounds just below `from` is not skipped; ffmpeg's
        // accurate seek then starts at the first frame at or after that time.
        let start = (clip.from - 0.5 / fps).max(0.0);
        command.args(["-ss", &format!("{start:.6}"), "-i"]).arg(clip.path);
    }
    // Each input's first frames, one after another: `trim` keeps a clip's frames, `concat` joins the clips
    // into one stream (they are of one size).
    let mut graph = String::new();
    for (i, clip) in decoded.iter().enumerate() {
        graph += &format!("[{i}:v]trim=end_frame={},setpts=PTS-STARTPTS,format=rgb24[c{i}];", clip.frames);
    }
    for i in 0..decoded.len() {
        graph += &format!("[c{i}]");
    }
    graph += &format!("concat=n={}:v=1:a=0[out]", decoded.len());
    // passthrough: one output frame per decoded frame, none duplicated or dropped to fit a frame rate.
    command.args(["-filter_complex", &graph, "-map", "[out]", "-fps_mode", "passthrough", "-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"]);
    let output = command.output().map_err(|e| format!("cannot run ffmpeg (install the ffmpeg package): {e}"))?;
    let frame = 3 * h * w;
    let frames: usize = clips.iter().map(|c| c.frames).sum();
    if !output.status.success() || output.stdout.len() != frames * frame {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let clip = decoded[0];
        if decoded.len() > 1 {
            // Decoded alone, the clip at fault gives the error that names it.
            for clip in &decoded {
                decode(std::slice::from_ref(*clip), fps, h, w)?;
            }
            return Err(format!(
                "ffmpeg could not decode {} clips together ({} and others), though each decodes alone: {}",
                decoded.len(),
                clip.path.display(),
                stderr.trim()
            ));
        }
        if !output.status.success() {
            return Err(format!("episode {}, '{}': {}: ffmpeg failed: {}", clip.episode, clip.camera, clip.path.display(), stderr.trim()));
        }
        return Err(format!(
            "episode {}, '{}': {}: ffmpeg gave {} bytes from {} s, expected {frames} frames of 3×{h}×{w} ({} bytes): the video is shorter or of another size",
            clip.episode,
            clip.camera,
            clip.path.display(),
            output.stdout.len(),
            clip.from,
            frames * frame
        ));
    }
    let mut rgb_frames = output.stdout.chunks(frame);
    Ok(clips
        .iter()
        .map(|clip| {
            let mut out = Vec::with_capacity(clip.frames * frame);
            for rgb in rgb_frames.by_ref().take(clip.frames) {
                // Interleaved RGB → CHW.
                for c in 0..3 {
                    out.extend((0..h * w).map(|p| rgb[p * 3 + c]));
                }
            }
            out
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fixture's camera: 10 frames of 32×32 at 10 fps (two episodes, 4 and 6 frames, in one file).
    fn fixture() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/lerobot_v3/video/videos/observation.images.cam/chunk-000/file-000.mp4")
    }

    #[test]
    fn clips_decoded_together_are_the_clips_decoded_alone() {
        let path = fixture();
        let clip = |episode, frame: usize, frames| Clip { episode, camera: "cam", path: &path, from: frame as f64 / 10.0, frames };
        let clips = [clip(1, 7, 2), clip(0, 1, 1), clip(0, 3, 0), clip(1, 4, 3), clip(0, 1, 1)];
        let together = decode(&clips, 10.0, 32, 32).unwrap();
        let alone: Vec<Vec<u8>> = clips.iter().map(|c| decode(std::slice::from_ref(c), 10.0, 32, 32).unwrap().remove(0)).collect();
        assert_eq!(together, alone);
        let lengths: Vec<usize> = together.iter().map(Vec::len).collect();
        assert_eq!(lengths, [2, 1, 0, 3, 1].map(|n| n * 3 * 32 * 32));
        // Different times give different frames (the fixture's gradients move every frame).
        assert_ne!(together[1], together[0][..3 * 32 * 32]);
    }

    #[test]
    fn a_clip_past_the_video_end_is_named_among_others() {
        let path = fixture();
        let clips = [
            Clip { episode: 0, camera: "cam", path: &path, from: 0.0, frames: 1 },
            Clip { episode: 1, camera: "cam", path: &path, from: 0.8, frames: 5 },
            Clip { episode: 0, camera: "cam", path: &path, from: 0.2, frames: 1 },
        ];
        let err = decode(&clips, 10.0, 32, 32).unwrap_err();
        assert!(err.starts_with("episode 1, 'cam': ") && err.contains("shorter"), "{err}");
    }
}
