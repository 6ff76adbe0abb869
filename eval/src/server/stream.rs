//! The socket under each websocket connection, watching the client's frames as they arrive.
//!
//! tungstenite buffers a frame until it is whole and says nothing about one in progress, so the server
//! cannot tell a client that stalls mid-frame from an idle one, nor bound how many large frames it holds
//! at once. [`FrameStream`] sits between the socket and tungstenite and follows the websocket framing of
//! the bytes it passes on (RFC 6455 §5.2: two header bytes, a 16- or 64-bit extended length, a 4-byte mask
//! key, the payload):
//! - [`FrameStream::partial_since`]: when the first byte of a message still incomplete arrived, and
//!   [`FrameStream::quiet_for`]: how long since its last byte;
//! - a data frame of at least [`LARGE_FRAME`] bytes reserves its length from the shared [`ByteBudget`]
//!   before its header is passed on (tungstenite reserves a buffer of the frame's size on reading the
//!   header); while the budget is spent the stream reports `WouldBlock`, so the client waits (TCP
//!   backpressure) instead of the server holding one more frame. The reservation is returned by
//!   [`FrameStream::release`] once the request is answered, or when the stream is dropped.

use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Frames at least this large reserve their size from the budget (small ones are cheap and many).
pub const LARGE_FRAME: u64 = 1 << 20;
/// How long a read waiting for the budget sleeps before reporting `WouldBlock` (the caller then looks at
/// its timeouts and the shutdown flag, and reads again).
const BUDGET_POLL: Duration = Duration::from_millis(50);

/// Bytes of large frames the server may hold at once, shared by every connection.
#[derive(Debug)]
pub struct ByteBudget {
    limit: u64,
    used: Mutex<u64>,
    freed: Condvar,
}

impl ByteBudget {
    pub fn new(limit: u64) -> Self {
        Self { limit, used: Mutex::new(0), freed: Condvar::new() }
    }

    /// Waits up to `timeout` for some of the budget to be returned.
    fn wait(&self, timeout: Duration) {
        let used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        let _ = self.freed.wait_timeout(used, timeout);
    }

    /// Reserves `n` bytes (a frame larger than the whole budget takes all of it) if they are free.
    fn try_acquire(&self, n: u64) -> Option<u64> {
        let n = n.min(self.limit);
        let mut used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        (*used + n <= self.limit).then(|| {
            *used += n;
            n
        })
    }

    fn release(&self, n: u64) {
        if n == 0 {
            return;
        }
        let mut used = self.used.lock().unwrap_or_else(|e| e.into_inner());
        *used = used.saturating_sub(n);
        self.freed.notify_all();
    }

    /// Bytes reserved now.
    pub fn in_use(&self) -> u64 {
        *self.used.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Where the parser is in the client's byte stream.
#[derive(Debug, Clone, Copy)]
enum Framing {
    /// At a frame header (passed on only whole, and for a large frame only once its size is reserved).
    Header,
    /// A payload of `left` bytes still to pass.
    Payload { left: u64, fin: bool, control: bool },
}

/// A client socket that follows the websocket frames it reads (see the module doc).
pub struct FrameStream {
    socket: TcpStream,
    budget: Arc<ByteBudget>,
    /// Bytes read from the socket (or left over from the HTTP handshake) not yet passed on.
    inbox: Vec<u8>,
    framing: Framing,
    /// A data message has begun (a data frame without FIN has passed).
    message_open: bool,
    partial_since: Option<Instant>,
    /// When the socket last gave bytes (or the budget last let a frame in).
    last_progress: Instant,
    /// The frame at the head of the inbox waits for the budget (the client's clock does not run meanwhile).
    blocked: bool,
    held: u64,
    /// Once a message has been arriving this long, reads report `TimedOut` (tungstenite keeps reading as
    /// long as bytes come, so a request trickling in would otherwise never return to the caller).
    message_deadline: Option<std::time::Duration>,
}

/// The length of the frame header at the start of `bytes`, once its first two bytes are there.
fn header_len(bytes: &[u8]) -> Option<usize> {
    let second = *bytes.get(1)?;
    let extended = match second & 0x7f {
        126 => 2,
        127 => 8,
        _ => 0,
    };
    Some(2 + extended + if second & 0x80 != 0 { 4 } else { 0 })
}

/// A whole frame header's fin and control bits and payload length.
fn parse_header(header: &[u8]) -> (bool, bool, u64) {
    let len = match header[1] & 0x7f {
        126 => u16::from_be_bytes([header[2], header[3]]) as u64,
        127 => header[2..10].iter().fold(0u64, |acc, b| acc << 8 | *b as u64),
        n => n as u64,
    };
    (header[0] & 0x80 != 0, header[0] & 0x08 != 0, len)
}

impl FrameStream {
    /// `early` holds bytes read past the HTTP request head: the first bytes of the websocket stream.
    pub fn new(socket: TcpStream, early: Vec<u8>, budget: Arc<ByteBudget>) -> Self {
        let last_progress = Instant::now();
        Self {
            socket,
            budget,
            inbox: early,
            framing: Framing::Header,
            message_open: false,
            partial_since: None,
            last_progress,
            blocked: false,
            held: 0,
            message_deadline: None,
        }
    }

    /// Reads report `TimedOut` once a message has been arriving for `deadline`.
    pub fn with_message_deadline(mut self, deadline: std::time::Duration) -> Self {
        self.message_deadline = Some(deadline);
        self
    }

    /// When the first byte of the message in progress arrived; `None` between messages and while the
    /// message waits for the byte budget (the wait is the server's, not the client's).
    pub fn partial_since(&self) -> Option<Instant> {
        self.partial_since.filter(|_| !self.blocked)
    }

    /// While a message arrives (not while it waits for the budget): how long since its last byte.
    pub fn quiet_for(&self) -> Option<std::time::Duration> {
        self.partial_since().map(|_| self.last_progress.elapsed())
    }

    /// Whether a message is in progress (arriving, or waiting for the budget).
    pub fn in_message(&self) -> bool {
        self.partial_since.is_some()
    }

    /// Returns the budget the answered request's frames reserved.
    pub fn release(&mut self) {
        self.budget.release(std::mem::take(&mut self.held));
    }

    /// Passes the whole frame header at `inbox[at..]` once it is there, fits in `room` and, for a large
    /// data frame, its size is reserved; returns its length, or 0 to wait.
    fn pass_header(&mut self, at: usize, room: usize) -> usize {
        let avail = &self.inbox[at..];
        let Some(need) = header_len(avail).filter(|n| *n <= avail.len() && *n <= room) else { return 0 };
        let (fin, control, len) = parse_header(&avail[..need]);
        if !control && len >= LARGE_FRAME {
            let Some(got) = self.budget.try_acquire(len) else {
                self.blocked = true;
                return 0;
            };
            self.held += got;
            if self.blocked {
                // The client's clock restarts once the server lets its frame in.
                self.blocked = false;
                self.partial_since = Some(Instant::now());
                self.last_progress = Instant::now();
            }
        }
        self.framing = Framing::Payload { left: len, fin, control };
        need
    }

    /// Passes on as much of the inbox as the framing allows into `out`, never past the end of a message
    /// (so that between requests tungstenite holds no bytes, and the connection can drop its buffers with
    /// the websocket around them); returns the count.
    fn pass(&mut self, out: &mut [u8]) -> usize {
        let mut n = 0;
        let mut ended = false;
        while n < out.len() && n < self.inbox.len() && !ended {
            self.partial_since.get_or_insert_with(Instant::now);
            match &mut self.framing {
                Framing::Header => match self.pass_header(n, out.len() - n) {
                    0 => break,
                    k => n += k,
                },
                Framing::Payload { left, .. } => {
                    let k = (*left).min((out.len() - n).min(self.inbox.len() - n) as u64) as usize;
                    *left -= k as u64;
                    n += k;
                }
            }
            ended = self.frame_done_if_empty();
        }
        out[..n].copy_from_slice(&self.inbox[..n]);
        self.inbox.drain(..n);
        n
    }

    /// At the end of a frame: back to headers, and the message ends with a final data frame (or a control
    /// frame outside a data message). Returns whether a data message ended.
    fn frame_done_if_empty(&mut self) -> bool {
        let Framing::Payload { left: 0, fin, control } = self.framing else { return false };
        if !control {
            self.message_open = !fin;
        }
        if !self.message_open {
            self.partial_since = None;
        }
        self.framing = Framing::Header;
        !control && fin
    }

    /// Reads more of the socket into the inbox; returns the count (0 at the end of the stream).
    fn fill(&mut self, chunk: usize) -> std::io::Result<usize> {
        let have = self.inbox.len();
        self.inbox.resize(have + chunk.max(64), 0);
        let result = self.socket.read(&mut self.inbox[have..]);
        self.inbox.truncate(have + *result.as_ref().unwrap_or(&0));
        if matches!(result, Ok(n) if n > 0) {
            self.last_progress = Instant::now();
        }
        result
    }
}

impl Read for FrameStream {
    fn read(&mut self, out: &mut [u8]) -> std::io::Result<usize> {
        if out.is_empty() {
            return Ok(0);
        }
        if self.partial_since().zip(self.message_deadline).is_some_and(|(since, limit)| since.elapsed() > limit) {
            return Err(std::io::Error::new(ErrorKind::TimedOut, "the message is past its deadline"));
        }
        loop {
            let n = self.pass(out);
            if n > 0 {
                return Ok(n);
            }
            if self.blocked {
                // Wait a little for a reservation to be returned rather than have the caller spin.
                self.budget.wait(BUDGET_POLL);
                return match self.pass(out) {
                    0 => Err(std::io::Error::new(ErrorKind::WouldBlock, "waiting for the server's byte budget")),
                    n => Ok(n),
                };
            }
            // A header not yet whole (or nothing at all): more from the socket.
            if self.fill(out.len())? == 0 {
                return Ok(0);
            }
        }
    }
}

impl Write for FrameStream {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.socket.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.socket.flush()
    }
}

impl Drop for FrameStream {
    fn drop(&mut self) {
        self.release();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A masked client frame (the mask key is 0, so the payload is as given).
    fn frame(fin: bool, opcode: u8, payload_len: u64) -> Vec<u8> {
        let mut out = vec![(fin as u8) << 7 | opcode];
        match payload_len {
            n if n < 126 => out.push(0x80 | n as u8),
            n if n <= u16::MAX as u64 => {
                out.push(0x80 | 126);
                out.extend((n as u16).to_be_bytes());
            }
            n => {
                out.push(0x80 | 127);
                out.extend(n.to_be_bytes());
            }
        }
        out.extend([0; 4]);
        out.extend(std::iter::repeat_n(7u8, payload_len as usize));
        out
    }

    /// A stream over a connected socket pair, whose inbox is fed directly.
    fn stream(budget: u64, bytes: Vec<u8>) -> FrameStream {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let client = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
        std::mem::forget(listener.accept().unwrap());
        FrameStream::new(client, bytes, Arc::new(ByteBudget::new(budget)))
    }

    fn drain(s: &mut FrameStream, chunk: usize) -> usize {
        let mut buf = vec![0; chunk];
        let mut total = 0;
        while !s.inbox.is_empty() {
            match s.pass(&mut buf) {
                0 => break,
                n => total += n,
            }
        }
        total
    }

    #[test]
    fn messages_are_followed_across_frames_and_reads() {
        let mut bytes = frame(false, 2, 300);
        bytes.extend(frame(true, 9, 4)); // a ping inside a fragmented message
        bytes.extend(frame(true, 0, 70_000));
        let len = bytes.len();
        let mut s = stream(1 << 30, bytes[..10].to_vec());
        assert_eq!(drain(&mut s, 14), 10, "a header is passed whole");
        assert!(s.in_message() && s.partial_since().is_some());
        s.inbox.extend_from_slice(&bytes[10..len - 1]);
        drain(&mut s, 4096);
        assert!(s.in_message(), "one byte of the final frame is missing");
        s.inbox.push(bytes[len - 1]);
        drain(&mut s, 4096);
        assert!(!s.in_message() && s.partial_since().is_none());
        // Two messages in one read: the first is passed on alone.
        let mut two = stream(1 << 30, [frame(true, 2, 5), frame(true, 2, 3)].concat());
        let mut buf = [0u8; 64];
        assert_eq!(two.pass(&mut buf), 11);
        assert_eq!(two.pass(&mut buf), 9);
        let mut ping = stream(1 << 30, frame(true, 9, 0));
        drain(&mut ping, 16);
        assert!(!ping.in_message(), "a control frame on its own is no message in progress");
    }

    #[test]
    fn large_frames_wait_for_the_budget_and_return_it() {
        let big = frame(true, 2, 3 << 20);
        let budget = Arc::new(ByteBudget::new(4 << 20));
        let mut a = stream(0, big.clone());
        let mut b = stream(0, big.clone());
        a.budget = budget.clone();
        b.budget = budget.clone();
        assert_eq!(drain(&mut a, 1 << 20), big.len());
        assert_eq!(budget.in_use(), 3 << 20);
        // The second frame waits, header and all (tungstenite would reserve its size on the header): the
        // first still holds the budget.
        assert_eq!(drain(&mut b, 1 << 20), 0);
        assert!(b.in_message() && b.partial_since().is_none(), "waiting is not the client's stall");
        a.release();
        assert_eq!(budget.in_use(), 0);
        assert_eq!(drain(&mut b, 1 << 20), big.len());
        assert!(b.partial_since().is_none() && !b.in_message());
        drop(b);
        assert_eq!(budget.in_use(), 0, "a dropped stream returns its reservation");
        // A frame larger than the whole budget takes all of it rather than waiting forever.
        let mut huge = stream(0, frame(true, 2, 5 << 20));
        huge.budget = budget.clone();
        drain(&mut huge, 1 << 20);
        assert!(!huge.in_message());
    }
}
