//! The docs match their sources: every table README.md quotes from a committed table (a
//! `<!-- table: PATH [columns: …] -->` marker directly above it) equals that table, as
//! `scripts/check_docs.sh` checks — and the checker fails, naming the line, when one figure is wrong.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

fn check_docs(root: Option<&Path>) -> Output {
    let script = repo_root().join("scripts/check_docs.sh");
    let mut cmd = Command::new("bash");
    cmd.arg(&script).current_dir(repo_root());
    if let Some(r) = root {
        cmd.arg(r);
    }
    cmd.output().expect("bash runs scripts/check_docs.sh")
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

/// The committed files the README's markers name (README line index of each marker too).
fn markers(readme: &str) -> Vec<(usize, String)> {
    readme
        .lines()
        .enumerate()
        .filter_map(|(i, l)| {
            let rest = l
                .trim()
                .strip_prefix("<!--")?
                .trim()
                .strip_prefix("table:")?;
            let path = rest.split_whitespace().next()?;
            Some((i, path.to_owned()))
        })
        .collect()
}

#[test]
fn readme_tables_equal_the_committed_tables_they_name() {
    let out = check_docs(None);
    assert!(
        out.status.success(),
        "scripts/check_docs.sh failed ({}):\n{}",
        out.status,
        text(&out)
    );
}

#[test]
fn the_checker_fails_on_a_wrong_figure_and_names_its_line() {
    let root = repo_root();
    let readme = std::fs::read_to_string(root.join("README.md")).expect("README.md");
    let marks = markers(&readme);
    assert!(
        marks.len() >= 5,
        "README.md should mark its quoted tables (found {} markers)",
        marks.len()
    );

    // A copy laid out as the checkout: README.md and every file a marker names.
    let dir = tempfile::tempdir().expect("tempdir");
    for (_, path) in &marks {
        let to = dir.path().join(path);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(root.join(path), &to).unwrap_or_else(|e| panic!("copy {path}: {e}"));
    }
    std::fs::write(dir.path().join("README.md"), &readme).unwrap();
    let out = check_docs(Some(dir.path()));
    assert!(
        out.status.success(),
        "the unchanged copy should pass:\n{}",
        text(&out)
    );

    // One figure of the first quoted table's first row, its last digit changed.
    let mut lines: Vec<String> = readme.lines().map(str::to_owned).collect();
    let row = marks[0].0 + 3; // marker, header, separator, first row
    let mut cells: Vec<String> = lines[row].split('|').map(str::to_owned).collect();
    let k = cells
        .iter()
        .position(|c| {
            c.contains('.') && c.trim().chars().all(|ch| ch.is_ascii_digit() || ch == '.')
        })
        .unwrap_or_else(|| panic!("no decimal figure in README.md:{}: {}", row + 1, lines[row]));
    let was = cells[k].trim().to_owned();
    let last = was.rfind(|ch: char| ch.is_ascii_digit()).unwrap();
    let d = was.as_bytes()[last] - b'0';
    let now = format!("{}{}{}", &was[..last], (d + 1) % 10, &was[last + 1..]);
    cells[k] = format!(" {now} ");
    lines[row] = cells.join("|");
    std::fs::write(dir.path().join("README.md"), lines.join("\n") + "\n").unwrap();

    let out = check_docs(Some(dir.path()));
    let said = text(&out);
    assert!(
        !out.status.success(),
        "the checker passed with {was} changed to {now} on README.md:{}:\n{said}",
        row + 1
    );
    let line = format!("README.md:{}:", row + 1);
    assert!(
        said.contains(&line) && said.contains(&now) && said.contains(&was),
        "the checker should name {line} and show {was} expected, {now} found:\n{said}"
    );
}
