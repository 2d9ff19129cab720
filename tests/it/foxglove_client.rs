//! A real Foxglove WebSocket client for the live-view tests (sync tungstenite over a
//! loopback TCP stream): the handshake, `serverInfo` and `advertise`, subscribing, and
//! reading message data with deadlines.

use serde_json::{json, Value};
use std::collections::HashMap;
use std::io::ErrorKind;
use std::net::TcpStream;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest;
use tungstenite::http::HeaderValue;
use tungstenite::{Message, WebSocket};

/// The subprotocol the foxglove 0.30 server accepts (it refuses the legacy
/// `foxglove.websocket.v1` alone with 400).
pub const SUBPROTOCOL: &str = "foxglove.sdk.v1";

/// A channel the server advertised.
pub struct Advertised {
    /// Channel id (what a subscription names).
    pub id: u64,
    /// Message encoding, e.g. `protobuf`.
    pub encoding: String,
    /// Schema name, e.g. `foxglove.PoseInFrame`.
    pub schema_name: String,
}

/// One `messageData` frame.
pub struct MessageData {
    /// The subscription it answers.
    pub subscription_id: u32,
    /// Log time, ns.
    pub log_time: u64,
    /// The encoded message.
    pub payload: Vec<u8>,
}

enum Frame {
    Json(Value),
    Data(MessageData),
    Other,
    Closed,
}

/// A connected client.
pub struct FoxgloveClient {
    ws: WebSocket<TcpStream>,
    /// The server's `serverInfo`.
    pub server_info: Value,
    /// Advertised channels by topic.
    pub channels: HashMap<String, Advertised>,
}

impl FoxgloveClient {
    /// Connect to 127.0.0.1:`port` and read `serverInfo` and `advertise` until every
    /// topic of `topics` is known; panics after `timeout`.
    pub fn connect(port: u16, topics: &[&str], timeout: Duration) -> FoxgloveClient {
        let stream = TcpStream::connect(("127.0.0.1", port)).expect("tcp connect");
        stream.set_nodelay(true).unwrap();
        let mut req = format!("ws://127.0.0.1:{port}/")
            .into_client_request()
            .unwrap();
        req.headers_mut().insert(
            "Sec-WebSocket-Protocol",
            HeaderValue::from_static(SUBPROTOCOL),
        );
        let (ws, resp) = tungstenite::client(req, stream).unwrap_or_else(|e| match e {
            tungstenite::HandshakeError::Failure(e) => panic!("handshake: {e}"),
            tungstenite::HandshakeError::Interrupted(_) => unreachable!("blocking stream"),
        });
        assert_eq!(
            resp.headers()
                .get("sec-websocket-protocol")
                .and_then(|v| v.to_str().ok()),
            Some(SUBPROTOCOL)
        );
        let mut c = FoxgloveClient {
            ws,
            server_info: Value::Null,
            channels: HashMap::new(),
        };
        let deadline = Instant::now() + timeout;
        while c.server_info.is_null() || !topics.iter().all(|t| c.channels.contains_key(*t)) {
            match c.next_frame(deadline) {
                Some(Frame::Json(v)) => c.absorb(v),
                Some(Frame::Closed) => panic!("server closed during the handshake"),
                Some(_) => {}
                None => panic!(
                    "no serverInfo/advertise for {topics:?} in {timeout:?}; have {:?}",
                    c.channels.keys().collect::<Vec<_>>()
                ),
            }
        }
        c
    }

    fn absorb(&mut self, v: Value) {
        match v["op"].as_str() {
            Some("serverInfo") => self.server_info = v,
            Some("advertise") => {
                for ch in v["channels"].as_array().expect("advertise channels") {
                    self.channels.insert(
                        ch["topic"].as_str().expect("topic").to_string(),
                        Advertised {
                            id: ch["id"].as_u64().expect("id"),
                            encoding: ch["encoding"].as_str().unwrap_or("").to_string(),
                            schema_name: ch["schemaName"].as_str().unwrap_or("").to_string(),
                        },
                    );
                }
            }
            _ => {}
        }
    }

    /// Subscribe `(subscription id, topic)` pairs.
    pub fn subscribe(&mut self, subs: &[(u32, &str)]) {
        let list: Vec<Value> = subs
            .iter()
            .map(|(id, topic)| {
                let ch = self
                    .channels
                    .get(*topic)
                    .unwrap_or_else(|| panic!("{topic} not advertised"));
                json!({ "id": id, "channelId": ch.id })
            })
            .collect();
        let msg = json!({ "op": "subscribe", "subscriptions": list });
        self.ws
            .send(Message::text(msg.to_string()))
            .expect("send subscribe");
    }

    /// The next frame before `deadline` (`None`: timed out).
    fn next_frame(&mut self, deadline: Instant) -> Option<Frame> {
        loop {
            let left = deadline.checked_duration_since(Instant::now())?;
            self.ws
                .get_ref()
                .set_read_timeout(Some(left.max(Duration::from_millis(1))))
                .unwrap();
            match self.ws.read() {
                Ok(Message::Text(t)) => {
                    return Some(Frame::Json(serde_json::from_str(t.as_str()).expect("json")))
                }
                Ok(Message::Binary(b)) => return Some(parse_binary(&b)),
                Ok(Message::Close(_)) => return Some(Frame::Closed),
                Ok(_) => continue,
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) =>
                {
                    continue
                }
                Err(tungstenite::Error::Io(e))
                    if matches!(
                        e.kind(),
                        ErrorKind::ConnectionReset
                            | ErrorKind::UnexpectedEof
                            | ErrorKind::BrokenPipe
                    ) =>
                {
                    return Some(Frame::Closed)
                }
                Err(
                    tungstenite::Error::ConnectionClosed
                    | tungstenite::Error::AlreadyClosed
                    | tungstenite::Error::Protocol(_),
                ) => return Some(Frame::Closed),
                Err(e) => panic!("websocket read: {e:?}"),
            }
        }
    }

    /// Collect message data until `done(&collected)`; panics on timeout or close.
    pub fn collect_until(
        &mut self,
        timeout: Duration,
        mut done: impl FnMut(&[MessageData]) -> bool,
    ) -> Vec<MessageData> {
        let deadline = Instant::now() + timeout;
        let mut got = Vec::new();
        while !done(&got) {
            match self.next_frame(deadline) {
                Some(Frame::Data(m)) => got.push(m),
                Some(Frame::Json(v)) => self.absorb(v),
                Some(Frame::Other) => {}
                Some(Frame::Closed) => panic!("server closed after {} messages", got.len()),
                None => panic!("timed out after {} messages", got.len()),
            }
        }
        got
    }

    /// Wait for the server to close the connection (true) or `timeout` (false).
    pub fn wait_closed(&mut self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            match self.next_frame(deadline) {
                Some(Frame::Closed) => return true,
                Some(_) => continue,
                None => return false,
            }
        }
    }
}

/// A binary server frame: opcode 0x01 (message data), subscription id u32 LE, log
/// time u64 LE (ns), payload.
fn parse_binary(b: &[u8]) -> Frame {
    match b {
        [0x01, sub @ ..] if sub.len() >= 12 => Frame::Data(MessageData {
            subscription_id: u32::from_le_bytes(sub[0..4].try_into().unwrap()),
            log_time: u64::from_le_bytes(sub[4..12].try_into().unwrap()),
            payload: sub[12..].to_vec(),
        }),
        _ => Frame::Other,
    }
}

/// Decode a protobuf payload into a Foxglove message.
pub fn decode<T: foxglove::Decode>(payload: &[u8]) -> T {
    T::decode(payload).expect("protobuf decode")
}
