//! The book has no dead links: every relative Markdown link (`[x](path)`, `![x](path)`) of
//! every page under `docs/`, of `README.md` and of `CHANGELOG.md` names an existing file or
//! folder; every `page.md#anchor` names a heading of that page (GitHub's slugs); every page
//! under `docs/` is listed in `docs/SUMMARY.md`, and every entry there exists inside `docs/`.
//! Links in fenced code blocks and inline code are not links; `http(s)://`, `mailto:` and
//! same-page `#anchor`s are not checked.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use crate::common::repo_root;

/// One link as written: the 1-based line it starts on and its target.
#[derive(Debug, Clone, PartialEq)]
struct Link {
    line: usize,
    target: String,
}

/// Every `*.md` under `docs/` (sorted), then `README.md` and `CHANGELOG.md`.
fn pages(root: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().and_then(|x| x.to_str()) == Some("md") {
                out.push(p);
            }
        }
    }
    let mut v = Vec::new();
    walk(&root.join("docs"), &mut v);
    v.sort();
    v.push(root.join("README.md"));
    v.push(root.join("CHANGELOG.md"));
    v
}

/// Is this line a code fence (```` ``` ```` or `~~~`, indented or not)? Returns its marker.
fn fence(line: &str) -> Option<(char, usize)> {
    let t = line.trim_start();
    for c in ['`', '~'] {
        let n = t.chars().take_while(|&x| x == c).count();
        if n >= 3 {
            return Some((c, n));
        }
    }
    None
}

/// The text of `md` with fenced code blocks blanked and inline code spans replaced by spaces
/// (line breaks kept, so offsets still give line numbers). Code spans are matched within a
/// paragraph (lines up to a blank line), as Markdown does.
fn prose(md: &str) -> String {
    let mut out = String::with_capacity(md.len());
    let mut open: Option<(char, usize)> = None;
    let mut para = String::new();
    let flush = |para: &mut String, out: &mut String| {
        out.push_str(&blank_code_spans(para));
        para.clear();
    };
    for line in md.split_inclusive('\n') {
        let body = line.trim_end_matches(['\n', '\r']);
        match (open, fence(body)) {
            (None, Some(f)) => {
                flush(&mut para, &mut out);
                open = Some(f);
                out.push_str(&blank(line));
            }
            (Some((c, n)), Some((c2, n2))) if c == c2 && n2 >= n && body.trim().len() == n2 => {
                open = None;
                out.push_str(&blank(line));
            }
            (Some(_), _) => out.push_str(&blank(line)),
            (None, None) if body.trim().is_empty() => {
                flush(&mut para, &mut out);
                out.push_str(line);
            }
            (None, None) => para.push_str(line),
        }
    }
    flush(&mut para, &mut out);
    out
}

/// Spaces for every character but line breaks.
fn blank(s: &str) -> String {
    s.chars()
        .map(|c| if c == '\n' { '\n' } else { ' ' })
        .collect()
}

/// Inline code spans (a run of n backticks up to the next run of exactly n) as spaces.
fn blank_code_spans(s: &str) -> String {
    let c: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut i = 0;
    while i < c.len() {
        if c[i] != '`' {
            out.push(c[i]);
            i += 1;
            continue;
        }
        let n = c[i..].iter().take_while(|&&x| x == '`').count();
        // The closing run: exactly n backticks.
        let mut j = i + n;
        let mut close = None;
        while j < c.len() {
            if c[j] == '`' {
                let m = c[j..].iter().take_while(|&&x| x == '`').count();
                if m == n {
                    close = Some(j);
                    break;
                }
                j += m;
            } else {
                j += 1;
            }
        }
        match close {
            Some(j) => {
                out.push_str(&blank(&c[i..j + n].iter().collect::<String>()));
                i = j + n;
            }
            None => {
                // A lone run is literal text.
                for _ in 0..n {
                    out.push('`');
                }
                i += n;
            }
        }
    }
    out
}

/// The inline links and images of `md` (`[text](target "title")`), and reference
/// definitions (`[label]: target`), outside code.
fn links(md: &str) -> Vec<Link> {
    let text = prose(md);
    let c: Vec<char> = text.chars().collect();
    let line_at = |pos: usize| 1 + c[..pos].iter().filter(|&&x| x == '\n').count();
    let mut out = Vec::new();
    let mut i = 0;
    while i + 1 < c.len() {
        if !(c[i] == ']' && c[i + 1] == '(') {
            i += 1;
            continue;
        }
        // The `[` that opens this link text, within the paragraph.
        let mut depth = 0usize;
        let mut k = i;
        let mut start = None;
        while k > 0 {
            k -= 1;
            match c[k] {
                ']' => depth += 1,
                '[' if depth == 0 => {
                    start = Some(k);
                    break;
                }
                '[' => depth -= 1,
                '\n' if k > 0 && c[k - 1] == '\n' => break,
                _ => {}
            }
        }
        let Some(start) = start else {
            i += 2;
            continue;
        };
        // The target: up to the `)` that balances, without an optional title.
        let mut j = i + 2;
        let mut parens = 0usize;
        while j < c.len() {
            match c[j] {
                '(' => parens += 1,
                ')' if parens == 0 => break,
                ')' => parens -= 1,
                '\n' => break,
                _ => {}
            }
            j += 1;
        }
        if j >= c.len() || c[j] != ')' {
            i += 2;
            continue;
        }
        let inner: String = c[i + 2..j].iter().collect();
        let inner = inner.trim();
        // `<a target with spaces>`, else the first word (a title may follow).
        let target = match inner.strip_prefix('<').and_then(|r| r.split_once('>')) {
            Some((t, _)) => t.to_string(),
            None => inner.split_whitespace().next().unwrap_or("").to_string(),
        };
        out.push(Link {
            line: line_at(start),
            target,
        });
        i = j + 1;
    }
    // Reference definitions: `[label]: target` at the start of a line.
    for (n, line) in text.lines().enumerate() {
        let t = line.trim_start();
        if let (true, Some(close)) = (t.starts_with('['), t.find("]:")) {
            let label = &t[1..close];
            if !label.is_empty() && !label.contains('[') && !label.contains(']') {
                if let Some(target) = t[close + 2..].split_whitespace().next() {
                    out.push(Link {
                        line: n + 1,
                        target: target.to_string(),
                    });
                }
            }
        }
    }
    out.sort_by_key(|l| l.line);
    out
}

/// GitHub's anchor for a heading's text: inline markup dropped, lowercase, every character
/// that is not a letter, digit, `-`, `_` or space dropped, spaces to `-`.
fn slug(heading: &str) -> String {
    // `[text](target)` shows as `text`.
    let mut plain = String::new();
    let c: Vec<char> = heading.chars().collect();
    let mut i = 0;
    while i < c.len() {
        if c[i] == ']' && c.get(i + 1) == Some(&'(') {
            let mut j = i + 2;
            while j < c.len() && c[j] != ')' {
                j += 1;
            }
            i = j + 1;
            continue;
        }
        plain.push(c[i]);
        i += 1;
    }
    plain
        .trim()
        .to_lowercase()
        .chars()
        .filter(|&ch| ch.is_alphanumeric() || ch == '-' || ch == '_' || ch == ' ')
        .map(|ch| if ch == ' ' { '-' } else { ch })
        .collect()
}

/// The anchors of a page's ATX headings, outside code; repeats get `-1`, `-2`, ... as on
/// GitHub.
fn anchors(md: &str) -> BTreeSet<String> {
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = BTreeSet::new();
    let mut open: Option<(char, usize)> = None;
    for line in md.lines() {
        match (open, fence(line)) {
            (None, Some(f)) => {
                open = Some(f);
                continue;
            }
            (Some((c, n)), Some((c2, n2))) if c == c2 && n2 >= n && line.trim().len() == n2 => {
                open = None;
                continue;
            }
            (Some(_), _) => continue,
            _ => {}
        }
        let t = line.trim_start();
        if line.len() - t.len() > 3 {
            continue;
        }
        let hashes = t.chars().take_while(|&c| c == '#').count();
        if !(1..=6).contains(&hashes) {
            continue;
        }
        let rest = &t[hashes..];
        if !(rest.is_empty() || rest.starts_with(' ')) {
            continue;
        }
        let text = rest.trim().trim_end_matches('#').trim();
        let base = slug(text);
        let n = seen.entry(base.clone()).or_insert(0);
        let anchor = if *n == 0 {
            base.clone()
        } else {
            format!("{base}-{n}")
        };
        *n += 1;
        out.insert(anchor);
    }
    out
}

/// `%20` and friends, for paths written URL-encoded.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 3 <= b.len() {
            if let Some(v) = s
                .get(i + 1..i + 3)
                .and_then(|h| u8::from_str_radix(h, 16).ok())
            {
                out.push(v);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn is_external(target: &str) -> bool {
    let t = target.to_ascii_lowercase();
    t.starts_with("http://") || t.starts_with("https://") || t.starts_with("mailto:")
}

/// Where a relative link of `page` points, and its anchor.
fn resolve(page: &Path, target: &str) -> (PathBuf, Option<String>) {
    let (path, anchor) = match target.split_once('#') {
        Some((p, a)) => (p, Some(a.to_string())),
        None => (target, None),
    };
    let path = path.split('?').next().unwrap_or(path);
    let dir = page.parent().unwrap_or(Path::new("."));
    (dir.join(percent_decode(path)), anchor)
}

fn rel(root: &Path, p: &Path) -> String {
    p.strip_prefix(root).unwrap_or(p).display().to_string()
}

/// Every problem of every page's links: `file:line: `target`: why`.
fn dead_links(root: &Path) -> Vec<String> {
    let mut bad = Vec::new();
    let mut headings: HashMap<PathBuf, BTreeSet<String>> = HashMap::new();
    for page in pages(root) {
        let Ok(md) = std::fs::read_to_string(&page) else {
            bad.push(format!("{}: cannot be read", rel(root, &page)));
            continue;
        };
        for l in links(&md) {
            let t = l.target.as_str();
            if t.is_empty() || t.starts_with('#') || is_external(t) || t.contains("://") {
                continue;
            }
            let at = format!("{}:{}", rel(root, &page), l.line);
            let (path, anchor) = resolve(&page, t);
            if !path.exists() {
                bad.push(format!("{at}: `{t}`: no such file or folder"));
                continue;
            }
            let Some(anchor) = anchor.filter(|a| !a.is_empty()) else {
                continue;
            };
            if path.extension().and_then(|x| x.to_str()) != Some("md") {
                continue;
            }
            let key = path.canonicalize().unwrap_or_else(|_| path.clone());
            let set = headings
                .entry(key)
                .or_insert_with(|| anchors(&std::fs::read_to_string(&path).unwrap_or_default()));
            if !set.contains(&percent_decode(&anchor).to_lowercase()) {
                bad.push(format!(
                    "{at}: `{t}`: `{}` has no heading `#{anchor}`",
                    rel(root, &path)
                ));
            }
        }
    }
    bad
}

/// SUMMARY.md's problems: an entry that does not exist or lies outside `docs/`, and every
/// page under `docs/` that it does not list.
fn summary_problems(root: &Path) -> Vec<String> {
    let docs = root.join("docs");
    let summary = docs.join("SUMMARY.md");
    let Ok(md) = std::fs::read_to_string(&summary) else {
        return vec!["docs/SUMMARY.md: missing".into()];
    };
    let docs_abs = docs.canonicalize().unwrap_or_else(|_| docs.clone());
    let mut bad = Vec::new();
    let mut listed = BTreeSet::new();
    for l in links(&md) {
        if l.target.starts_with('#') || is_external(&l.target) {
            continue;
        }
        let (path, _) = resolve(&summary, &l.target);
        let at = format!("docs/SUMMARY.md:{}", l.line);
        match path.canonicalize() {
            Ok(p) if p.starts_with(&docs_abs) => {
                listed.insert(p);
            }
            Ok(_) => bad.push(format!(
                "{at}: `{}`: outside docs/ (the book's pages live in docs/)",
                l.target
            )),
            Err(_) => bad.push(format!("{at}: `{}`: no such page", l.target)),
        }
    }
    for page in pages(root) {
        let Ok(p) = page.canonicalize() else { continue };
        if !p.starts_with(&docs_abs) || p == summary.canonicalize().unwrap_or_default() {
            continue;
        }
        if !listed.contains(&p) {
            bad.push(format!(
                "{}: not listed in docs/SUMMARY.md",
                rel(root, &page)
            ));
        }
    }
    bad
}

#[test]
fn docs_every_relative_link_and_anchor_resolves() {
    let bad = dead_links(&repo_root());
    assert!(
        bad.is_empty(),
        "{} dead links in the book:\n  {}",
        bad.len(),
        bad.join("\n  ")
    );
}

#[test]
fn docs_summary_lists_every_page_and_only_pages_that_exist() {
    let bad = summary_problems(&repo_root());
    assert!(
        bad.is_empty(),
        "docs/SUMMARY.md and the pages under docs/ disagree:\n  {}",
        bad.join("\n  ")
    );
}

#[test]
fn docs_checker_finds_links_outside_code_and_slugs_like_github() {
    let md = "# A `code` title: with, punctuation!\n\
              See [a](a.md#x) and ![img](../i.png \"title\").\n\
              `[not](a-link.md)` and\n\
              ```\n[not](in-a-fence.md)\n```\n\
              - [b](b/c.md) then [c](<d e.md>)\n\
              [wrapped\ntext](w.md)\n\
              [ref]: r.md\n\
              ## Twice\n## Twice\n";
    let found: Vec<(usize, String)> = links(md).into_iter().map(|l| (l.line, l.target)).collect();
    assert_eq!(
        found,
        vec![
            (2, "a.md#x".to_string()),
            (2, "../i.png".to_string()),
            (7, "b/c.md".to_string()),
            (7, "d e.md".to_string()),
            (8, "w.md".to_string()),
            (10, "r.md".to_string()),
        ]
    );
    let a = anchors(md);
    assert!(a.contains("a-code-title-with-punctuation"), "{a:?}");
    assert!(a.contains("twice") && a.contains("twice-1"), "{a:?}");
    assert_eq!(
        slug("Bad rows: `on_error` and the `rejected` table"),
        "bad-rows-on_error-and-the-rejected-table"
    );
    assert_eq!(slug("7-Scenes: δ<1.25 (IRLS)"), "7-scenes-δ125-irls");
}

#[test]
fn docs_checker_reports_each_dead_link_bad_anchor_and_unlisted_page_by_line() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path();
    std::fs::create_dir_all(root.join("docs/guide")).unwrap();
    let write = |p: &str, s: &str| std::fs::write(root.join(p), s).unwrap();
    write(
        "docs/SUMMARY.md",
        "# Summary\n\n- [A](guide/a.md)\n- [Gone](guide/gone.md)\n- [Out](../README.md)\n",
    );
    write(
        "docs/guide/a.md",
        "# A\n\n## Real heading\n\n[ok](#anything) [ok](a.md#real-heading) [web](https://x.y/z)\n\
         [bad anchor](a.md#no-such-heading)\n\n```\n[in code](nowhere.md)\n```\n\
         ![missing](../img/none.png) [folder](../guide)\n",
    );
    write("docs/orphan.md", "# Orphan\n");
    write(
        "README.md",
        "[book](docs/SUMMARY.md) [dead](docs/nothing.md)\n",
    );
    write("CHANGELOG.md", "# Changelog\n");
    let links = dead_links(root);
    assert_eq!(
        links,
        vec![
            "docs/SUMMARY.md:4: `guide/gone.md`: no such file or folder".to_string(),
            "docs/guide/a.md:6: `a.md#no-such-heading`: `docs/guide/a.md` has no heading \
             `#no-such-heading`"
                .to_string(),
            "docs/guide/a.md:11: `../img/none.png`: no such file or folder".to_string(),
            "README.md:1: `docs/nothing.md`: no such file or folder".to_string(),
        ]
    );
    let summary = summary_problems(root);
    assert_eq!(
        summary,
        vec![
            "docs/SUMMARY.md:4: `guide/gone.md`: no such page".to_string(),
            "docs/SUMMARY.md:5: `../README.md`: outside docs/ (the book's pages live in docs/)"
                .to_string(),
            "docs/orphan.md: not listed in docs/SUMMARY.md".to_string(),
        ]
    );
}
