//! Headless Chromium through chromedriver (the WebDriver protocol over
//! [`http`](crate::http)), for the dashboard's browser tests. Debian's
//! `chromium` and `chromium-driver` packages provide both; nothing is
//! downloaded. Without them the test fails and says what to install.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::Engine;
use serde_json::{Value, json};

use crate::http::http;
use crate::wait::wait_until;

/// WebDriver's key for an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

fn program(env: &str, default: &str) -> PathBuf {
    let p = PathBuf::from(std::env::var_os(env).unwrap_or_else(|| default.into()));
    assert!(
        p.is_file(),
        "the dashboard's browser test needs headless Chromium and its driver: {} is missing. \
         Install them with `apt-get update && apt-get install -y chromium chromium-driver` \
         (or set {env} to the program)",
        p.display()
    );
    p
}

/// A browser session; dropping it ends the session and the driver.
#[derive(Debug)]
pub struct Browser {
    driver: std::process::Child,
    addr: SocketAddr,
    session: String,
    _profile: tempfile::TempDir,
}

impl Browser {
    /// Starts chromedriver and a headless Chromium session, 1280×1000.
    pub async fn start() -> Browser {
        let chromium = program("TRUNKCAL_CHROMIUM", "/usr/bin/chromium");
        let chromedriver = program("TRUNKCAL_CHROMEDRIVER", "/usr/bin/chromedriver");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let addr: SocketAddr = ([127, 0, 0, 1], port).into();
        let driver = std::process::Command::new(&chromedriver)
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", chromedriver.display()));
        wait_until(
            Duration::from_secs(20),
            "chromedriver is ready",
            async || match http(addr, "GET", "/status", &[], None).await {
                Ok(r) if r.json()["value"]["ready"] == true => Ok(()),
                other => Err(format!("{other:?}")),
            },
        )
        .await;
        let profile = tempfile::tempdir().expect("a browser profile directory");
        let args = [
            "--headless".to_string(),
            "--no-sandbox".into(),
            "--disable-gpu".into(),
            "--disable-dev-shm-usage".into(),
            "--disable-background-networking".into(),
            "--disable-component-update".into(),
            "--disable-sync".into(),
            "--no-first-run".into(),
            "--window-size=1280,1000".into(),
            format!("--user-data-dir={}", profile.path().display()),
        ];
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": chromium, "args": args},
        }}});
        let mut b = Browser {
            driver,
            addr,
            session: String::new(),
            _profile: profile,
        };
        let v = b.command("POST", "/session", Some(caps)).await;
        b.session = v["sessionId"]
            .as_str()
            .unwrap_or_else(|| panic!("no session id: {v}"))
            .to_string();
        b
    }

    /// One WebDriver command; its `value`, or a panic with the driver's error.
    async fn command(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        match self.try_command(method, path, body).await {
            Ok(v) => v,
            Err(e) => panic!("WebDriver {method} {path}: {e}"),
        }
    }

    async fn try_command(
        &self,
        method: &str,
        path: &str,
        body: Option<Value>,
    ) -> Result<Value, String> {
        let body = body.map(|b| b.to_string());
        let headers: &[(&str, &str)] = if body.is_some() {
            &[("Content-Type", "application/json")]
        } else {
            &[]
        };
        let r = http(
            self.addr,
            method,
            path,
            headers,
            body.as_deref().map(str::as_bytes),
        )
        .await
        .map_err(|e| e.to_string())?;
        let v = r.json();
        if r.status != 200 {
            return Err(format!("{} {}", r.status, v["value"]));
        }
        Ok(v["value"].clone())
    }

    fn at(&self, rest: &str) -> String {
        format!("/session/{}{rest}", self.session)
    }

    /// WebDriver's key codes for [`Browser::press`].
    pub const TAB: &'static str = "\u{E004}";
    pub const ENTER: &'static str = "\u{E007}";

    pub async fn goto(&self, url: &str) {
        self.command("POST", &self.at("/url"), Some(json!({"url": url})))
            .await;
    }

    /// The element `css` selects, if there is one now.
    pub async fn find(&self, css: &str) -> Option<String> {
        let body = json!({"using": "css selector", "value": css});
        self.try_command("POST", &self.at("/element"), Some(body))
            .await
            .ok()
            .and_then(|v| v[ELEMENT].as_str().map(str::to_string))
    }

    /// Waits (up to 30 s) until `css` selects an element; its reference.
    pub async fn wait_for(&self, css: &str) -> String {
        wait_until(
            Duration::from_secs(30),
            &format!("the page shows {css}"),
            async || self.find(css).await,
        )
        .await
    }

    /// Runs `script` (a function body; `arguments` are `args`) in the page.
    pub async fn eval(&self, script: &str, args: Vec<Value>) -> Value {
        let body = json!({"script": script, "args": args});
        self.command("POST", &self.at("/execute/sync"), Some(body))
            .await
    }

    pub async fn type_into(&self, css: &str, text: &str) {
        let e = self.wait_for(css).await;
        self.command(
            "POST",
            &self.at(&format!("/element/{e}/value")),
            Some(json!({"text": text})),
        )
        .await;
    }

    pub async fn click(&self, css: &str) {
        let e = self.wait_for(css).await;
        self.command(
            "POST",
            &self.at(&format!("/element/{e}/click")),
            Some(json!({})),
        )
        .await;
    }

    /// The visible text of the element `css` selects (waiting for it).
    pub async fn text(&self, css: &str) -> String {
        let e = self.wait_for(css).await;
        self.command("GET", &self.at(&format!("/element/{e}/text")), None)
            .await
            .as_str()
            .unwrap_or_default()
            .to_string()
    }

    /// Presses and releases one key (a WebDriver key code such as
    /// [`Browser::TAB`]) wherever the focus is, as a keyboard user would.
    pub async fn press(&self, key: &str) {
        let body = json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
            {"type": "keyDown", "value": key},
            {"type": "keyUp", "value": key},
        ]}]});
        self.command("POST", &self.at("/actions"), Some(body)).await;
    }

    /// Resizes the window (a taller one shows more of a page in a screenshot).
    pub async fn set_window(&self, width: u32, height: u32) {
        let body = json!({"width": width, "height": height});
        self.command("POST", &self.at("/window/rect"), Some(body))
            .await;
    }

    /// Writes a PNG of the window to `path`.
    pub async fn screenshot(&self, path: &Path) {
        let v = self.command("GET", &self.at("/screenshot"), None).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().expect("a base64 screenshot"))
            .expect("valid base64");
        std::fs::write(path, png)
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", path.display()));
    }

    /// Ends the session (Chromium exits) and the driver.
    pub async fn quit(mut self) {
        let _ = self.try_command("DELETE", &self.at(""), None).await;
        self.session.clear();
    }
}

impl Drop for Browser {
    /// A test that panicked still closes Chromium (the session's DELETE,
    /// sent blocking: there is no runtime to rely on here) and the driver.
    fn drop(&mut self) {
        if !self.session.is_empty() {
            use std::io::{Read, Write};
            if let Ok(mut s) =
                std::net::TcpStream::connect_timeout(&self.addr, Duration::from_secs(2))
            {
                let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
                let req = format!(
                    "DELETE /session/{} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n\r\n",
                    self.session, self.addr
                );
                let _ = s.write_all(req.as_bytes());
                let _ = s.read_to_end(&mut Vec::new());
            }
        }
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}
