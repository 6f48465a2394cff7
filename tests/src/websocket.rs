//! A minimal WebSocket client (RFC 6455) for [`Firefox`](crate::Firefox)'s
//! WebDriver BiDi server on loopback: text messages out (masked, as a client
//! must), whole messages in (fragments joined, pings answered). Written
//! here rather than taken from a crate because a WebSocket crate's
//! dependencies change the features of crates the server shares, which
//! rebuilds the whole workspace for one test; this needs only a TCP stream.

use std::net::SocketAddr;

use base64::Engine;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

/// An open connection.
#[derive(Debug)]
pub(crate) struct WebSocket {
    stream: BufReader<TcpStream>,
    /// Varies the masking key per frame (RFC 6455 §5.3 asks a browser's
    /// key to be unpredictable against proxies; there is none on loopback).
    frames: u64,
}

fn broken(what: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidData, what.to_string())
}

const TEXT: u8 = 0x1;
const CLOSE: u8 = 0x8;
const PING: u8 = 0x9;
const PONG: u8 = 0xA;

impl WebSocket {
    /// The opening handshake for `path` (§4.1): a `101` with `Upgrade:
    /// websocket`, or the error says what answered instead.
    pub(crate) async fn connect(addr: SocketAddr, path: &str) -> std::io::Result<WebSocket> {
        let mut stream = BufReader::new(TcpStream::connect(addr).await?);
        let nonce: [u8; 16] = std::array::from_fn(|i| (std::process::id() as u8) ^ (i as u8 * 37));
        let key = base64::engine::general_purpose::STANDARD.encode(nonce);
        let head = format!(
            "GET {path} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        );
        stream.get_mut().write_all(head.as_bytes()).await?;
        let mut reply = Vec::new();
        loop {
            let mut line = String::new();
            if stream.read_line(&mut line).await? == 0 {
                return Err(broken(format!("closed during the handshake: {reply:?}")));
            }
            if line == "\r\n" {
                break;
            }
            reply.push(line.trim_end().to_ascii_lowercase());
        }
        let switched = reply
            .first()
            .is_some_and(|s| s.split(' ').nth(1) == Some("101"));
        let upgraded = reply
            .iter()
            .any(|h| h.starts_with("upgrade:") && h.ends_with("websocket"));
        if !(switched && upgraded) {
            return Err(broken(format!("not a WebSocket handshake: {reply:?}")));
        }
        Ok(WebSocket { stream, frames: 0 })
    }

    async fn send_frame(&mut self, opcode: u8, payload: &[u8]) -> std::io::Result<()> {
        self.frames += 1;
        let mask = (self.frames.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 17).to_be_bytes();
        let mask = [mask[0], mask[3], mask[5], mask[7]];
        let mut frame = vec![0x80 | opcode];
        match payload.len() {
            n @ 0..=125 => frame.push(0x80 | n as u8),
            n @ 126..=0xFFFF => {
                frame.push(0x80 | 126);
                frame.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                frame.push(0x80 | 127);
                frame.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        frame.extend_from_slice(&mask);
        frame.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.stream.get_mut().write_all(&frame).await
    }

    /// Sends one text message in one frame.
    pub(crate) async fn send(&mut self, text: &str) -> std::io::Result<()> {
        self.send_frame(TEXT, text.as_bytes()).await
    }

    /// The next whole data message, as text.
    pub(crate) async fn recv(&mut self) -> std::io::Result<String> {
        let mut message = Vec::new();
        loop {
            let mut h = [0u8; 2];
            self.stream.read_exact(&mut h).await?;
            let (fin, opcode) = (h[0] & 0x80 != 0, h[0] & 0x0F);
            let len = match h[1] & 0x7F {
                126 => u64::from(self.stream.read_u16().await?),
                127 => self.stream.read_u64().await?,
                n => u64::from(n),
            };
            let mask = if h[1] & 0x80 != 0 {
                let mut m = [0u8; 4];
                self.stream.read_exact(&mut m).await?;
                Some(m)
            } else {
                None
            };
            let mut payload = vec![0u8; usize::try_from(len).map_err(broken)?];
            self.stream.read_exact(&mut payload).await?;
            if let Some(m) = mask {
                payload
                    .iter_mut()
                    .enumerate()
                    .for_each(|(i, b)| *b ^= m[i % 4]);
            }
            match opcode {
                PING => self.send_frame(PONG, &payload).await?,
                PONG => {}
                CLOSE => return Err(broken("the browser closed the WebSocket")),
                _ => {
                    message.extend_from_slice(&payload);
                    if fin {
                        return String::from_utf8(message).map_err(broken);
                    }
                }
            }
        }
    }
}
