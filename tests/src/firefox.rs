//! Headless Firefox through its built-in WebDriver BiDi server (a
//! WebSocket at `ws://127.0.0.1:PORT/session`), for the dashboard's browser
//! tests. Debian's `firefox-esr` package is all it needs: geckodriver,
//! the classic WebDriver bridge, is not packaged. Without Firefox the test
//! fails and says what to install.
//!
//! The methods mirror [`Browser`](crate::Browser)'s, so one test flow runs
//! in both. Clicks and typing are input actions (`input.performActions`)
//! at the element, as a user's, not `element.click()` from a script.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use base64::Engine;
use serde_json::{Value, json};
use tokio::sync::Mutex;

use crate::wait::wait_until;
use crate::websocket::WebSocket;

/// The longest one BiDi command may take (a navigation on a loaded machine
/// is the slowest).
const COMMAND_TIMEOUT: Duration = Duration::from_secs(60);

/// A Firefox session; dropping it ends Firefox.
#[derive(Debug)]
pub struct Firefox {
    child: std::process::Child,
    ws: Mutex<(WebSocket, u64)>,
    /// The top-level browsing context (the tab) every command acts on.
    context: String,
    _profile: tempfile::TempDir,
}

fn firefox() -> PathBuf {
    let p = PathBuf::from(
        std::env::var_os("TRUNKCAL_FIREFOX").unwrap_or_else(|| "/usr/bin/firefox-esr".into()),
    );
    assert!(
        p.is_file(),
        "the dashboard's Firefox test needs headless Firefox: {} is missing. Install it with \
         `apt-get update && apt-get install -y firefox-esr` (or set TRUNKCAL_FIREFOX to the program)",
        p.display()
    );
    p
}

impl Firefox {
    /// Starts headless Firefox with a fresh profile and a BiDi session on
    /// its one tab, a 1280×1000 viewport.
    pub async fn start() -> Firefox {
        let program = firefox();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let addr: SocketAddr = ([127, 0, 0, 1], port).into();
        let profile = tempfile::tempdir().expect("a browser profile directory");
        let mut child = std::process::Command::new(&program)
            .args(["--headless", "--no-remote", "--remote-debugging-port"])
            .arg(port.to_string())
            .arg("--profile")
            .arg(profile.path())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", program.display()));
        let ws = wait_until(
            Duration::from_secs(60),
            "Firefox's WebDriver BiDi server accepts a WebSocket",
            async || {
                if let Ok(Some(status)) = child.try_wait() {
                    panic!("{} exited at start: {status}", program.display());
                }
                WebSocket::connect(addr, "/session").await
            },
        )
        .await;
        let mut f = Firefox {
            child,
            ws: Mutex::new((ws, 0)),
            context: String::new(),
            _profile: profile,
        };
        f.command("session.new", json!({"capabilities": {}})).await;
        let tree = f
            .command("browsingContext.getTree", json!({"maxDepth": 0}))
            .await;
        f.context = tree["contexts"][0]["context"]
            .as_str()
            .unwrap_or_else(|| panic!("no browsing context: {tree}"))
            .to_string();
        f.set_window(1280, 1000).await;
        f
    }

    /// One BiDi command; its `result`, or the browser's error.
    async fn try_command(&self, method: &str, params: Value) -> Result<Value, String> {
        let mut guard = self.ws.lock().await;
        let (ws, last) = &mut *guard;
        *last += 1;
        let id = *last;
        let exchange = async {
            let msg = json!({"id": id, "method": method, "params": params});
            ws.send(&msg.to_string()).await.map_err(|e| e.to_string())?;
            loop {
                let text = ws.recv().await.map_err(|e| e.to_string())?;
                let v: Value = serde_json::from_str(&text).map_err(|e| format!("{e}: {text}"))?;
                // Events (none subscribed) and other ids are not this answer.
                if v["id"] != id {
                    continue;
                }
                return match v["type"].as_str() {
                    Some("success") => Ok(v["result"].clone()),
                    _ => Err(format!("{}: {}", v["error"], v["message"])),
                };
            }
        };
        tokio::time::timeout(COMMAND_TIMEOUT, exchange)
            .await
            .map_err(|_| format!("no answer within {COMMAND_TIMEOUT:?}"))?
    }

    async fn command(&self, method: &str, params: Value) -> Value {
        self.try_command(method, params)
            .await
            .unwrap_or_else(|e| panic!("WebDriver BiDi {method}: {e}"))
    }

    /// Calls `function` (a JavaScript function expression) in the page with
    /// string arguments; the BiDi remote value it returned.
    async fn call(&self, function: &str, args: &[&str]) -> Result<Value, String> {
        let arguments: Vec<Value> = args
            .iter()
            .map(|a| json!({"type": "string", "value": a}))
            .collect();
        let r = self
            .try_command(
                "script.callFunction",
                json!({
                    "functionDeclaration": function,
                    "arguments": arguments,
                    "target": {"context": self.context},
                    "awaitPromise": true,
                    "resultOwnership": "none",
                }),
            )
            .await?;
        match r["type"].as_str() {
            Some("success") => Ok(r["result"].clone()),
            _ => Err(format!(
                "the script threw: {}",
                r["exceptionDetails"]["text"]
            )),
        }
    }

    pub async fn goto(&self, url: &str) {
        self.command(
            "browsingContext.navigate",
            json!({"context": self.context, "url": url, "wait": "complete"}),
        )
        .await;
    }

    /// Runs `script` (a function body; `arguments` are `args`, a returned
    /// promise is awaited) in the page, as [`Browser::eval`](crate::Browser::eval)
    /// does; what it returns, through JSON.
    pub async fn eval(&self, script: &str, args: Vec<Value>) -> Value {
        let function = format!(
            "async (args) => {{ const r = await (function () {{ {script} }}).apply(null, JSON.parse(args)); \
             return JSON.stringify(r === undefined ? null : r); }}"
        );
        let args = Value::Array(args).to_string();
        let r = self
            .call(&function, &[&args])
            .await
            .unwrap_or_else(|e| panic!("{e} in {script}"));
        serde_json::from_str(r["value"].as_str().unwrap_or("null"))
            .unwrap_or_else(|e| panic!("not JSON ({e}): {r}"))
    }

    /// Whether `css` selects an element now.
    pub async fn find(&self, css: &str) -> bool {
        self.eval(
            "return document.querySelector(arguments[0]) !== null;",
            vec![json!(css)],
        )
        .await
            == json!(true)
    }

    /// Waits (up to 30 s) until `css` selects an element.
    pub async fn wait_for(&self, css: &str) {
        wait_until(
            Duration::from_secs(30),
            &format!("the page shows {css}"),
            async || self.find(css).await,
        )
        .await
    }

    /// The element `css` selects, scrolled into view: its BiDi reference.
    async fn element(&self, css: &str) -> Value {
        self.wait_for(css).await;
        let node = self
            .call(
                "(css) => { const e = document.querySelector(css); \
                 e.scrollIntoView({block: 'center'}); return e; }",
                &[css],
            )
            .await
            .unwrap_or_else(|e| panic!("{css}: {e}"));
        json!({"sharedId": node["sharedId"].as_str().unwrap_or_else(|| panic!("not a node: {node}"))})
    }

    async fn actions(&self, actions: Value) {
        self.command(
            "input.performActions",
            json!({"context": self.context, "actions": [actions]}),
        )
        .await;
    }

    /// A left click in the middle of the element, as a mouse makes it.
    pub async fn click(&self, css: &str) {
        let element = self.element(css).await;
        self.actions(json!({"type": "pointer", "id": "mouse",
            "parameters": {"pointerType": "mouse"}, "actions": [
            {"type": "pointerMove", "x": 0, "y": 0, "origin": {"type": "element", "element": element}},
            {"type": "pointerDown", "button": 0},
            {"type": "pointerUp", "button": 0},
        ]}))
        .await;
    }

    /// Clicks into the field and types `text` key by key.
    pub async fn type_into(&self, css: &str, text: &str) {
        self.click(css).await;
        let keys: Vec<Value> = text
            .chars()
            .flat_map(|c| {
                [
                    json!({"type": "keyDown", "value": c.to_string()}),
                    json!({"type": "keyUp", "value": c.to_string()}),
                ]
            })
            .collect();
        self.actions(json!({"type": "key", "id": "keyboard", "actions": keys}))
            .await;
    }

    /// The visible text of the element `css` selects (waiting for it).
    pub async fn text(&self, css: &str) -> String {
        self.wait_for(css).await;
        self.eval(
            "return document.querySelector(arguments[0]).innerText;",
            vec![json!(css)],
        )
        .await
        .as_str()
        .unwrap_or_default()
        .to_string()
    }

    /// Sets the viewport (a taller one shows more of a page in a screenshot).
    pub async fn set_window(&self, width: u32, height: u32) {
        self.command(
            "browsingContext.setViewport",
            json!({"context": self.context, "viewport": {"width": width, "height": height}}),
        )
        .await;
    }

    /// Writes a PNG of the viewport to `path`.
    pub async fn screenshot(&self, path: &Path) {
        let v = self
            .command(
                "browsingContext.captureScreenshot",
                json!({"context": self.context}),
            )
            .await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v["data"].as_str().expect("a base64 screenshot"))
            .expect("valid base64");
        std::fs::write(path, png)
            .unwrap_or_else(|e| panic!("cannot write {}: {e}", path.display()));
    }

    /// Closes the browser (`browser.close` ends the session) and waits for
    /// it to exit; killed if it has not within 20 s.
    pub async fn quit(mut self) {
        let _ = self.try_command("browser.close", json!({})).await;
        // A std child has no exit notification to await: look until it is
        // gone. A hung exit must not fail a test that passed; Drop kills it.
        let _ = tokio::time::timeout(Duration::from_secs(20), async {
            while matches!(self.child.try_wait(), Ok(None)) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
        .await;
    }
}

impl Drop for Firefox {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
