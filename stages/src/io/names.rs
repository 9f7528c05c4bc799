//! Names of what the stages write for a scene: [`scene_folder`], the folder `export` (and
//! `infer`) writes a scene's files under and `report` links to.

/// `<dataset>/<scene>` as a folder name: characters other than letters, digits, `.`, `-`, `_`
/// become `_`, and no segment starts with `_` or `.` (reserved by the engine, hidden on Unix).
pub fn scene_folder(dataset: &str, scene: &str) -> String {
    let seg = |s: &str| -> String {
        let t: String = s
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || "-_.".contains(c) {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        match t.chars().next() {
            None => "unnamed".into(),
            Some('_') | Some('.') => format!("s{t}"),
            _ => t,
        }
    };
    let parts: Vec<String> = dataset
        .split('/')
        .chain(scene.split('/'))
        .filter(|s| !s.is_empty())
        .map(seg)
        .collect();
    parts.join("/")
}
