//! Module layering (issue 11 item 10): `vision` does not import from `daemon` (they share the
//! leaf modules `position`, `geo` and `planner`), so the pipeline builds and tests without the
//! daemon and the two cannot grow into each other again.

use std::path::Path;

#[test]
fn vision_does_not_import_the_daemon() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/vision");
    let mut offending = Vec::new();
    for entry in std::fs::read_dir(&dir).expect("src/vision") {
        let path = entry.expect("entry").path();
        let text = std::fs::read_to_string(&path).expect("source file");
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if code.contains("crate::daemon") || code.contains("homeward::daemon") {
                offending.push(format!("{}:{}: {}", path.display(), i + 1, line.trim()));
            }
        }
    }
    assert!(
        offending.is_empty(),
        "vision imports the daemon:\n{}",
        offending.join("\n")
    );
}
