//! Loopback-HTTP test harness: a real server (embedded tiny model) on 127.0.0.1:0 and a blocking
//! client that returns (status, JSON body) for every answer, errors included.

#![allow(dead_code)] // each test binary uses its own subset of these helpers

use std::io::Cursor;
use std::time::{Duration, Instant};

use base64::Engine;
use image::{ImageFormat, Rgb, RgbImage};
use navheads_server::{RunningServer, ServeConfig};
use serde_json::{Value, json};

pub struct TestServer {
    pub server: RunningServer,
    agent: ureq::Agent,
    key: Option<String>,
}

/// A config for tests: loopback on a free port, the embedded tiny model.
pub fn test_config() -> ServeConfig {
    ServeConfig {
        bind: "127.0.0.1:0".parse().unwrap(),
        ..ServeConfig::default()
    }
}

impl TestServer {
    /// Starts the server and waits until `/readyz` is 200 (the tiny model's warm-up pass).
    pub fn start(config: ServeConfig) -> Self {
        let key = config.api_key.clone();
        let server = RunningServer::start(config).expect("server starts");
        let agent = ureq::AgentBuilder::new()
            .timeout(Duration::from_secs(120))
            .build();
        let t = TestServer { server, agent, key };
        let started = Instant::now();
        loop {
            let (status, _) = t.get("/readyz");
            if status == 200 {
                break;
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "server never became ready"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        t
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.server.url())
    }

    fn authorized(&self, req: ureq::Request) -> ureq::Request {
        match &self.key {
            Some(key) => req.set("Authorization", &format!("Bearer {key}")),
            None => req,
        }
    }

    /// A request without the server's key.
    pub fn raw(&self, method: &str, path: &str) -> ureq::Request {
        self.agent.request(method, &self.url(path))
    }

    pub fn get(&self, path: &str) -> (u16, Value) {
        answer(self.authorized(self.raw("GET", path)).call())
    }

    pub fn get_text(&self, path: &str) -> (u16, String) {
        match self.authorized(self.raw("GET", path)).call() {
            Ok(r) => (r.status(), r.into_string().unwrap()),
            Err(ureq::Error::Status(code, r)) => (code, r.into_string().unwrap()),
            Err(e) => panic!("transport error: {e}"),
        }
    }

    /// Any method, no body.
    pub fn call(&self, method: &str, path: &str) -> (u16, Value) {
        answer(self.authorized(self.raw(method, path)).call())
    }

    pub fn delete(&self, path: &str) -> (u16, Value) {
        answer(self.authorized(self.raw("DELETE", path)).call())
    }

    pub fn post(&self, path: &str, body: &Value) -> (u16, Value) {
        answer(self.authorized(self.raw("POST", path)).send_json(body))
    }

    pub fn post_empty(&self, path: &str) -> (u16, Value) {
        answer(self.authorized(self.raw("POST", path)).call())
    }

    pub fn post_bytes(&self, path: &str, body: &[u8]) -> (u16, Value) {
        answer(
            self.authorized(self.raw("POST", path))
                .set("Content-Type", "application/json")
                .send_bytes(body),
        )
    }

    /// Creates an episode (201 expected) and returns its id.
    pub fn create(&self, body: Value) -> String {
        let (status, v) = self.post("/v1/episodes", &body);
        assert_eq!(status, 201, "{v}");
        v["episode_id"].as_str().unwrap().to_string()
    }

    /// Posts a step with frame `seed` at x = `x`.
    pub fn step(&self, id: &str, seed: u8, x: f64, extra: Value) -> (u16, Value) {
        let mut body =
            json!({"image": frame_b64(seed), "pose": {"x": x, "y": 0.0, "z": 0.0, "yaw": 0.0}});
        if let (Some(b), Some(e)) = (body.as_object_mut(), extra.as_object()) {
            b.extend(e.clone());
        }
        self.post(&format!("/v1/episodes/{id}/steps"), &body)
    }

    /// A step that must succeed.
    pub fn step_ok(&self, id: &str, seed: u8, x: f64, extra: Value) -> Value {
        let (status, v) = self.step(id, seed, x, extra);
        assert_eq!(status, 200, "{v}");
        v
    }
}

fn answer(result: Result<ureq::Response, ureq::Error>) -> (u16, Value) {
    let response = match result {
        Ok(r) => r,
        Err(ureq::Error::Status(_, r)) => r,
        Err(e) => panic!("transport error: {e}"),
    };
    let status = response.status();
    let text = response.into_string().unwrap();
    let value = if text.is_empty() {
        Value::Null
    } else {
        serde_json::from_str(&text).unwrap_or(Value::String(text))
    };
    (status, value)
}

/// A 48×32 PNG whose content depends on `seed` (so consecutive frames differ), base64.
pub fn frame_b64(seed: u8) -> String {
    let img = RgbImage::from_fn(48, 32, |x, y| {
        Rgb([
            (x as u8)
                .wrapping_mul(5)
                .wrapping_add(seed.wrapping_mul(37)),
            (y as u8).wrapping_mul(7),
            seed,
        ])
    });
    let mut bytes = Cursor::new(Vec::new());
    img.write_to(&mut bytes, ImageFormat::Png).unwrap();
    base64::engine::general_purpose::STANDARD.encode(bytes.into_inner())
}

/// A PNG that declares `width` × `height` but carries almost no pixel data (a decompression bomb's
/// shape), base64.
pub fn png_bomb_b64(width: u32, height: u32) -> String {
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, data) in [
        (&b"IHDR"[..], &ihdr[..]),
        (b"IDAT", &[0x78, 0x9c, 0x03, 0x00][..]),
        (b"IEND", &[][..]),
    ] {
        let mut chunk = kind.to_vec();
        chunk.extend_from_slice(data);
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(&chunk);
        out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    }
    base64::engine::general_purpose::STANDARD.encode(out)
}

fn crc32(data: &[u8]) -> u32 {
    let mut crc = 0xffff_ffffu32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xedb8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// The error code of an error body.
pub fn code(v: &Value) -> &str {
    v["error"]["code"]
        .as_str()
        .unwrap_or_else(|| panic!("not an error body: {v}"))
}

/// Debian's `redis-server` on a free loopback port, without persistence, stopped by its PID when
/// dropped (or by [`RedisServer::kill`]).
pub struct RedisServer {
    child: std::process::Child,
    pub port: u16,
}

impl RedisServer {
    pub fn start() -> Self {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        Self::start_on(port)
    }

    pub fn start_on(port: u16) -> Self {
        let child = std::process::Command::new("redis-server")
            .args(["--bind", "127.0.0.1", "--port", &port.to_string()])
            .args([
                "--save",
                "",
                "--appendonly",
                "no",
                "--protected-mode",
                "yes",
            ])
            .stdout(std::process::Stdio::null())
            .spawn()
            .expect(
                "redis-server runs (Debian's redis-server package; scripts/test.sh installs it)",
            );
        let started = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "redis-server never listened on {port}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        RedisServer { child, port }
    }

    pub fn url(&self) -> String {
        format!("redis://127.0.0.1:{}", self.port)
    }

    /// SIGKILL, then wait for it.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for RedisServer {
    fn drop(&mut self) {
        self.kill();
    }
}
