//! `homeward plan` as a process: one answer line per request line, flushed at once (each
//! answer is read before the next request is written), and bad input does not stop it.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};

#[test]
fn answers_line_by_line_and_survives_bad_requests() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_homeward"))
        .arg("plan")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("start homeward plan");
    let mut stdin = child.stdin.take().expect("stdin");
    let mut stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut ask = |line: &str| -> Value {
        stdin.write_all(line.as_bytes()).expect("write");
        stdin.write_all(b"\n").expect("write");
        stdin.flush().expect("flush");
        let mut answer = String::new();
        stdout.read_line(&mut answer).expect("read");
        serde_json::from_str(&answer).unwrap_or_else(|e| panic!("{answer:?}: {e}"))
    };
    let fig4b = r#"{"keyframes": [[0,0],[-50,0],[-50,10],[50,10],[50,100]], "position": [0,100], "alpha_deg": 2.8624}"#;
    let v = ask(fig4b);
    assert_eq!(v["leg"], "shortcut");
    let dir = v["direction"].as_array().expect("direction");
    assert!(
        (dir[0].as_f64().unwrap()).abs() < 1e-9 && (dir[1].as_f64().unwrap() + 1.0).abs() < 1e-9
    );
    assert!(
        ask("{oops")["error"]
            .as_str()
            .unwrap()
            .contains("bad request")
    );
    assert!(
        ask(r#"{"keyframes": [[0,0]], "position": [0, NaN], "alpha_deg": 3}"#)["error"].is_string()
    );
    assert!(ask(r#"{"keyframes": [[0,0],[1,0]], "position": [0.5,0], "alpha_deg": 3, "edge": 7}"#)["error"]
        .as_str()
        .unwrap()
        .contains("edge"));
    // A relocalization point on the first edge: follow it home (the paper: a direct
    // connection; the default strategy: the shortest route, the same here).
    let reloc = r#"{"keyframes": [[0,0],[-50,0],[-50,10],[50,10],[50,100]], "position": [-25,0], "alpha_deg": 2.8624, "edge": 0}"#;
    let v = ask(&reloc.replace("}", r#", "strategy": "paper"}"#));
    assert_eq!(v["leg"], "follow", "{v}");
    assert_eq!(v["case"], "direct");
    assert_eq!(v["waypoints"], serde_json::json!([[0.0, 0.0]]));
    let v = ask(reloc);
    assert_eq!(
        (v["leg"].as_str(), v["strategy"].as_str()),
        (Some("follow"), Some("homeward")),
        "{v}"
    );
    assert_eq!(v["waypoints"], serde_json::json!([[0.0, 0.0]]));
    let v = ask(&fig4b.replace("}", r#", "strategy": "retrace"}"#));
    assert_eq!(v["leg"], "follow");
    assert_eq!(v["waypoints"].as_array().unwrap().len(), 5);
    drop(stdin);
    assert!(child.wait().expect("exit").success());
}
