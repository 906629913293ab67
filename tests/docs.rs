//! README.md and docs/ stay true to the project: every relative link (and its `#anchor`)
//! resolves, every `ccl …` command in a shell block parses against the command line, and
//! every inline `ccl …` names a real subcommand.

use ccl::cli::Cli;
use clap::{CommandFactory, Parser};
use std::path::{Path, PathBuf};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// README.md and every Markdown page under docs/.
fn pages() -> Vec<PathBuf> {
    let mut pages = vec![root().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .expect("docs/ exists")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    assert!(!docs.is_empty(), "docs/ holds no page");
    pages.extend(docs);
    pages
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The lines of a page outside fenced code blocks.
fn prose(text: &str) -> Vec<&str> {
    let mut inside = false;
    text.lines()
        .filter(|l| {
            if l.trim_start().starts_with("```") {
                inside = !inside;
                return false;
            }
            !inside
        })
        .collect()
}

fn anchors(page: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(page).unwrap();
    prose(&text)
        .into_iter()
        .filter_map(|l| l.strip_prefix('#'))
        .map(|l| slug(l.trim_start_matches('#')))
        .collect()
}

/// The targets of `[text](target)` and `![alt](target)` on the prose lines.
fn links(text: &str) -> Vec<String> {
    let mut out = vec![];
    for line in prose(text) {
        let mut rest = line;
        while let Some(at) = rest.find("](") {
            rest = &rest[at + 2..];
            if let Some(end) = rest.find(')') {
                out.push(rest[..end].to_string());
                rest = &rest[end..];
            }
        }
    }
    out
}

#[test]
fn every_relative_link_resolves() {
    let mut broken = vec![];
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for link in links(&text) {
            if link.starts_with("http://") || link.starts_with("https://") {
                continue;
            }
            let (file, anchor) = link.split_once('#').unwrap_or((&link, ""));
            let target = if file.is_empty() {
                page.clone()
            } else {
                page.parent().unwrap().join(file)
            };
            if !target.exists() {
                broken.push(format!("{}: {link} (no such file)", page.display()));
            } else if !anchor.is_empty()
                && target.extension().is_some_and(|e| e == "md")
                && !anchors(&target).iter().any(|a| a == anchor)
            {
                broken.push(format!("{}: {link} (no such heading)", page.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

/// Splits a shell line into words, keeping quoted strings whole; stops at a pipe, a
/// redirection, `&&`, `;` or a comment.
fn words(line: &str) -> Vec<String> {
    let (mut out, mut word, mut quote) = (vec![], String::new(), None);
    for c in line.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), c) => word.push(c),
            (None, '\'' | '"') => quote = Some(c),
            (None, ' ' | '\t') => {
                if !word.is_empty() {
                    out.push(std::mem::take(&mut word));
                }
            }
            (None, c) => word.push(c),
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    let end = out
        .iter()
        .position(|w| {
            ["|", "&&", ";", ">", "2>", ">>", "&"].contains(&w.as_str()) || w.starts_with('#')
        })
        .unwrap_or(out.len());
    out.truncate(end);
    out
}

/// Every `ccl …` command of the shell blocks of a page, continuation lines joined.
fn shell_commands(text: &str) -> Vec<Vec<String>> {
    let (mut commands, mut inside, mut pending) = (vec![], false, String::new());
    for line in text.lines() {
        let fence = line.trim_start();
        if let Some(lang) = fence.strip_prefix("```") {
            inside = !inside && ["sh", "bash", "shell", "console"].contains(&lang.trim());
            continue;
        }
        if !inside {
            continue;
        }
        let line = line.trim();
        if let Some(head) = line.strip_suffix('\\') {
            pending += head;
            pending.push(' ');
            continue;
        }
        let whole = std::mem::take(&mut pending) + line;
        let mut w = words(whole.trim_start_matches("$ "));
        if w.first().is_some_and(|w| w == "cargo") {
            match w.iter().position(|x| x == "--") {
                Some(at) if w.get(1).is_some_and(|x| x == "run") => {
                    w.drain(..=at);
                    w.insert(0, "ccl".into());
                }
                _ => continue,
            }
        }
        if w.first().is_some_and(|w| w == "ccl") {
            commands.push(w);
        }
    }
    commands
}

#[test]
fn every_ccl_command_in_a_shell_block_parses() {
    let mut wrong = vec![];
    let mut seen = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for words in shell_commands(&text) {
            seen += 1;
            if let Err(e) = Cli::try_parse_from(&words) {
                use clap::error::ErrorKind::{DisplayHelp, DisplayVersion};
                if !matches!(e.kind(), DisplayHelp | DisplayVersion) {
                    let first = e.to_string().lines().next().unwrap_or_default().to_string();
                    wrong.push(format!(
                        "{}: `{}`: {first}",
                        page.display(),
                        words.join(" ")
                    ));
                }
            }
        }
    }
    assert!(
        seen > 10,
        "only {seen} commands found: is the extraction broken?"
    );
    assert!(
        wrong.is_empty(),
        "commands that do not parse:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn every_inline_ccl_command_names_a_subcommand() {
    let tree = Cli::command();
    let mut wrong = vec![];
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for line in prose(&text) {
            for (k, span) in line.split('`').enumerate() {
                let Some(rest) = span.strip_prefix("ccl ") else {
                    continue;
                };
                if k % 2 == 0 {
                    continue; // outside a code span
                }
                let mut w = rest.split_whitespace();
                let first = w.next().unwrap_or_default();
                // An option of `ccl` itself, or a synopsis's placeholder (`ccl COMMAND`).
                let placeholder = |s: &str| s.chars().all(|c| c.is_ascii_uppercase() || c == '_');
                if first.starts_with('-') || placeholder(first) {
                    continue;
                }
                let Some(command) = tree.find_subcommand(first) else {
                    wrong.push(format!("{}: `{span}`", page.display()));
                    continue;
                };
                if command.has_subcommands() {
                    let second = w.next().unwrap_or_default();
                    if command.find_subcommand(second).is_none()
                        && !second.starts_with('-')
                        && !placeholder(second)
                    {
                        wrong.push(format!("{}: `{span}`", page.display()));
                    }
                }
            }
        }
    }
    assert!(
        wrong.is_empty(),
        "not ccl subcommands:\n{}",
        wrong.join("\n")
    );
}

#[test]
fn the_extraction_sees_what_it_checks() {
    let page = "text [a](x.md#b) ![c](img.png)\n```sh\nccl run experiments/smoke.toml \\\n  --seed 1 # note\ncargo run --release -- data summary --protocol p.toml | head\ncargo test --release\n```\n";
    assert_eq!(links(page), ["x.md#b", "img.png"]);
    assert_eq!(
        shell_commands(page),
        [
            vec!["ccl", "run", "experiments/smoke.toml", "--seed", "1"],
            vec!["ccl", "data", "summary", "--protocol", "p.toml"],
        ]
    );
    assert_eq!(
        slug("Where its learning stops: submaps"),
        "where-its-learning-stops-submaps"
    );
    assert!(Cli::try_parse_from(["ccl", "run", "x.toml", "--sed", "1"]).is_err());
}
