//! Video frames in and out through the system FFmpeg (`ffmpeg-next`).
//!
//! LeRobot stores cameras as mp4 (AV1 by default, H.264 in older sets) and finds the frame of a
//! data row by its timestamp, within 1e-4 s. [`decode_at`] does the same: it seeks to the first
//! wanted time, decodes forward and keeps, for each wanted timestamp in order, the frame whose
//! presentation time is within the tolerance — so a video that is shorter than its episode, or
//! whose frames do not line up with the data, is an error naming the file and the first time
//! that has no frame, never a silently repeated or shifted image.
//!
//! [`VideoWriter`] is the other direction, for `ptpdata export --to lerobot-v3`: RGB frames →
//! yuv420p → libsvtav1 (AV1) or libx264 (H.264) in an mp4, at a constant frame rate, with a
//! keyframe every 2 frames like LeRobot's writer (so random access stays cheap).

use std::path::{Path, PathBuf};
use std::sync::Once;

use ffmpeg_next as ffmpeg;
use ffmpeg_next::format::Pixel;
use ffmpeg_next::software::scaling;
use ffmpeg_next::util::frame::video::Video as Frame;

/// Errors of video decoding and encoding.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum VideoError {
    /// FFmpeg failed on the file.
    #[error("{}: {what}: {message}", file.display())]
    Ffmpeg {
        /// The video file.
        file: PathBuf,
        /// What was being done.
        what: &'static str,
        /// FFmpeg's message.
        message: String,
    },
    /// The video has no frame within the tolerance of a wanted time.
    #[error("{}: no frame at t = {wanted:.4} s (within {tolerance} s){}; the video has {decoded} frames from the seek point{}", file.display(), if *past_end { " — the video is shorter than the episode" } else { "" }, match last { Some(t) => format!(", the last at {t:.4} s"), None => String::new() })]
    NoFrame {
        /// The video file.
        file: PathBuf,
        /// The time asked for, in seconds from the start of the file.
        wanted: f64,
        /// The tolerance.
        tolerance: f64,
        /// Frames decoded.
        decoded: usize,
        /// The presentation time of the last decoded frame.
        last: Option<f64>,
        /// Whether the video ended before the wanted time.
        past_end: bool,
    },
    /// The frames are not the size the dataset says.
    #[error("{}: frames are {got_w}×{got_h}, the dataset says {want_w}×{want_h}", file.display())]
    Size {
        /// The video file.
        file: PathBuf,
        /// Width decoded.
        got_w: u32,
        /// Height decoded.
        got_h: u32,
        /// Width expected.
        want_w: u32,
        /// Height expected.
        want_h: u32,
    },
}

fn ff<'a>(file: &'a Path, what: &'static str) -> impl FnOnce(ffmpeg::Error) -> VideoError + 'a {
    move |e| VideoError::Ffmpeg {
        file: file.to_path_buf(),
        what,
        message: e.to_string(),
    }
}

/// Initialises FFmpeg once and silences its log (errors come back as values).
pub fn init() {
    static INIT: Once = Once::new();
    INIT.call_once(|| {
        // SVT-AV1 prints its configuration banner at info level unless told otherwise.
        if std::env::var_os("SVT_LOG").is_none() {
            std::env::set_var("SVT_LOG", "1");
        }
        let _ = ffmpeg::init();
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Fatal);
    });
}

/// The index and time base (seconds per tick) of the file's best video stream.
fn best_video(
    ictx: &ffmpeg::format::context::Input,
    path: &Path,
) -> Result<(usize, f64), VideoError> {
    let s = ictx
        .streams()
        .best(ffmpeg::media::Type::Video)
        .ok_or_else(|| VideoError::Ffmpeg {
            file: path.to_path_buf(),
            what: "find a video stream",
            message: "the file has no video stream".into(),
        })?;
    Ok((s.index(), f64::from(s.time_base())))
}

/// Decodes, from `path`, the frames at `times` (seconds from the start of the file, ascending),
/// each within `tolerance`, as RGB24 HWC bytes of `width`×`height`, concatenated in `times` order.
pub fn decode_at(
    path: &Path,
    times: &[f64],
    tolerance: f64,
    width: u32,
    height: u32,
) -> Result<Vec<u8>, VideoError> {
    init();
    let frame_bytes = width as usize * height as usize * 3;
    let mut out = Vec::with_capacity(frame_bytes * times.len());
    if times.is_empty() {
        return Ok(out);
    }
    let mut ictx = ffmpeg::format::input(path).map_err(ff(path, "open"))?;
    let (index, tb) = best_video(&ictx, path)?;
    let params = ictx.stream(index).expect("index is valid").parameters();
    let mut ctx = ffmpeg::codec::context::Context::from_parameters(params)
        .map_err(ff(path, "read the stream parameters"))?;
    // One thread per decoder: the ingest pipeline decodes several episodes at once.
    ctx.set_threading(ffmpeg::codec::threading::Config {
        kind: ffmpeg::codec::threading::Type::Frame,
        count: 1,
        ..Default::default()
    });
    let mut dec = ctx
        .decoder()
        .video()
        .map_err(ff(path, "open the decoder"))?;
    if dec.width() != width || dec.height() != height {
        return Err(VideoError::Size {
            file: path.to_path_buf(),
            got_w: dec.width(),
            got_h: dec.height(),
            want_w: width,
            want_h: height,
        });
    }
    // Seek (to the keyframe at or before) the first time wanted, when it is not the start.
    if times[0] > 0.5 {
        let ts = ((times[0] - 0.25) * 1e6) as i64;
        ictx.seek(ts, ..ts).map_err(ff(path, "seek"))?;
    }
    let mut scaler: Option<scaling::Context> = None;
    let mut next = 0usize;
    let mut decoded = 0usize;
    let mut last: Option<f64> = None;
    let mut frame = Frame::empty();
    let mut rgb = Frame::empty();

    // Takes every frame the decoder has ready; returns true when all times are filled.
    let mut take = |dec: &mut ffmpeg::decoder::Video,
                    out: &mut Vec<u8>,
                    next: &mut usize|
     -> Result<bool, VideoError> {
        while dec.receive_frame(&mut frame).is_ok() {
            let Some(pts) = frame.timestamp().or(frame.pts()) else {
                continue;
            };
            let t = pts as f64 * tb;
            decoded += 1;
            last = Some(t);
            if *next < times.len() && times[*next] < t - tolerance {
                return Err(VideoError::NoFrame {
                    file: path.to_path_buf(),
                    wanted: times[*next],
                    tolerance,
                    decoded,
                    last,
                    past_end: false,
                });
            }
            if *next < times.len() && (t - times[*next]).abs() <= tolerance {
                let sc = match &mut scaler {
                    Some(s) => s,
                    None => scaler.insert(
                        scaling::Context::get(
                            frame.format(),
                            frame.width(),
                            frame.height(),
                            Pixel::RGB24,
                            width,
                            height,
                            scaling::Flags::BILINEAR | scaling::Flags::ACCURATE_RND,
                        )
                        .map_err(ff(path, "set up the colour conversion"))?,
                    ),
                };
                sc.run(&frame, &mut rgb)
                    .map_err(ff(path, "convert a frame to RGB"))?;
                let stride = rgb.stride(0);
                let data = rgb.data(0);
                let row = width as usize * 3;
                // Several wanted times may fall on one frame only if they are closer than the
                // tolerance, which LeRobot's own loader would also resolve to this frame.
                while *next < times.len() && (t - times[*next]).abs() <= tolerance {
                    for y in 0..height as usize {
                        out.extend_from_slice(&data[y * stride..y * stride + row]);
                    }
                    *next += 1;
                }
                if *next == times.len() {
                    return Ok(true);
                }
            }
        }
        Ok(false)
    };

    let mut done = false;
    for (stream, packet) in ictx.packets() {
        if stream.index() != index {
            continue;
        }
        dec.send_packet(&packet)
            .map_err(ff(path, "decode a packet"))?;
        if take(&mut dec, &mut out, &mut next)? {
            done = true;
            break;
        }
    }
    if !done {
        dec.send_eof().map_err(ff(path, "flush the decoder"))?;
        take(&mut dec, &mut out, &mut next)?;
    }
    if next < times.len() {
        return Err(VideoError::NoFrame {
            file: path.to_path_buf(),
            wanted: times[next],
            tolerance,
            decoded,
            last,
            past_end: true,
        });
    }
    Ok(out)
}

/// Video codecs [`VideoWriter`] can write.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    /// AV1 through libsvtav1 (LeRobot's default).
    Av1,
    /// H.264 through libx264.
    H264,
}

impl Codec {
    /// The name LeRobot's info.json uses.
    pub fn lerobot_name(self) -> &'static str {
        match self {
            Codec::Av1 => "av1",
            Codec::H264 => "h264",
        }
    }
}

/// Writes RGB24 frames into an mp4 at a constant frame rate.
pub struct VideoWriter {
    path: PathBuf,
    octx: ffmpeg::format::context::Output,
    enc: ffmpeg::encoder::Video,
    scaler: scaling::Context,
    width: u32,
    height: u32,
    frames: i64,
    enc_tb: ffmpeg::Rational,
    yuv: Frame,
    rgb: Frame,
}

impl VideoWriter {
    /// Creates `path` (an .mp4) for `width`×`height` frames at `fps` (an integer frame rate).
    pub fn create(
        path: &Path,
        codec: Codec,
        width: u32,
        height: u32,
        fps: u32,
    ) -> Result<VideoWriter, VideoError> {
        init();
        let mut octx = ffmpeg::format::output(path).map_err(ff(path, "create"))?;
        let name = match codec {
            Codec::Av1 => "libsvtav1",
            Codec::H264 => "libx264",
        };
        let c = ffmpeg::encoder::find_by_name(name).ok_or_else(|| VideoError::Ffmpeg {
            file: path.to_path_buf(),
            what: "find the encoder",
            message: format!("FFmpeg has no {name} encoder"),
        })?;
        let global = octx
            .format()
            .flags()
            .contains(ffmpeg::format::Flags::GLOBAL_HEADER);
        let mut ost = octx.add_stream(c).map_err(ff(path, "add a stream"))?;
        let mut ectx = ffmpeg::codec::context::Context::new_with_codec(c)
            .encoder()
            .video()
            .map_err(ff(path, "make the encoder"))?;
        let enc_tb = ffmpeg::Rational::new(1, fps as i32);
        ectx.set_width(width);
        ectx.set_height(height);
        ectx.set_format(Pixel::YUV420P);
        ectx.set_time_base(enc_tb);
        ectx.set_frame_rate(Some(ffmpeg::Rational::new(fps as i32, 1)));
        ectx.set_gop(2);
        ectx.set_max_b_frames(0);
        // Closed GOPs: without it libsvtav1 makes "forward" keyframes, which the mp4 does not mark
        // as sync samples, so a reader could only seek to the very first frame.
        let mut flags = ffmpeg::codec::Flags::CLOSED_GOP;
        if global {
            flags |= ffmpeg::codec::Flags::GLOBAL_HEADER;
        }
        ectx.set_flags(flags);
        let mut opts = ffmpeg::Dictionary::new();
        match codec {
            Codec::Av1 => {
                opts.set("crf", "20");
                opts.set("preset", "10");
            }
            Codec::H264 => {
                opts.set("crf", "10");
                opts.set("preset", "veryfast");
            }
        }
        let enc = ectx.open_with(opts).map_err(ff(path, "open the encoder"))?;
        ost.set_parameters(&enc);
        ost.set_time_base(enc_tb);
        octx.write_header().map_err(ff(path, "write the header"))?;
        let scaler = scaling::Context::get(
            Pixel::RGB24,
            width,
            height,
            Pixel::YUV420P,
            width,
            height,
            scaling::Flags::BILINEAR | scaling::Flags::ACCURATE_RND,
        )
        .map_err(ff(path, "set up the colour conversion"))?;
        Ok(VideoWriter {
            path: path.to_path_buf(),
            octx,
            enc,
            scaler,
            width,
            height,
            frames: 0,
            enc_tb,
            yuv: Frame::empty(),
            rgb: Frame::new(Pixel::RGB24, width, height),
        })
    }

    /// Frames written so far.
    pub fn frames(&self) -> i64 {
        self.frames
    }

    /// Appends one RGB24 HWC frame.
    pub fn push(&mut self, rgb: &[u8]) -> Result<(), VideoError> {
        let row = self.width as usize * 3;
        assert_eq!(rgb.len(), row * self.height as usize, "frame size");
        let stride = self.rgb.stride(0);
        let data = self.rgb.data_mut(0);
        for y in 0..self.height as usize {
            data[y * stride..y * stride + row].copy_from_slice(&rgb[y * row..(y + 1) * row]);
        }
        self.scaler
            .run(&self.rgb, &mut self.yuv)
            .map_err(ff(&self.path, "convert a frame to yuv420p"))?;
        self.yuv.set_pts(Some(self.frames));
        self.frames += 1;
        self.enc
            .send_frame(&self.yuv)
            .map_err(ff(&self.path, "encode a frame"))?;
        self.drain()
    }

    fn drain(&mut self) -> Result<(), VideoError> {
        let ost_tb = self.octx.stream(0).expect("one stream").time_base();
        let mut packet = ffmpeg::Packet::empty();
        while self.enc.receive_packet(&mut packet).is_ok() {
            packet.set_stream(0);
            // Every frame lasts one tick of 1/fps. Packets flushed at the end come back without a
            // duration, and the mp4 muxer then ends the edit list one frame early (the last frame
            // would be flagged discard and never decoded).
            packet.set_duration(1);
            packet.rescale_ts(self.enc_tb, ost_tb);
            packet
                .write_interleaved(&mut self.octx)
                .map_err(ff(&self.path, "write a packet"))?;
        }
        Ok(())
    }

    /// Flushes the encoder and writes the trailer.
    pub fn finish(mut self) -> Result<(), VideoError> {
        self.enc
            .send_eof()
            .map_err(ff(&self.path, "flush the encoder"))?;
        self.drain()?;
        self.octx
            .write_trailer()
            .map_err(ff(&self.path, "write the trailer"))?;
        Ok(())
    }
}
