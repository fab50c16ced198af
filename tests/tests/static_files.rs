//! The web root serves regular files inside it only: dotfiles, `..`, symlinks that leave the
//! root and non-regular files (a FIFO, which used to hang the request) are 404s; the index,
//! other files and symlinks within the root are served. Real server, raw HTTP client.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use mambatalk_tests::*;

fn status(response: &str) -> u16 {
    response
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0)
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_regular_files_inside_the_web_root_are_served() {
    let dir = std::env::temp_dir().join(format!("mambatalk-static-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let root = dir.join("web");
    std::fs::create_dir_all(root.join("sub")).unwrap();
    std::fs::write(root.join("index.html"), "<html>index</html>").unwrap();
    std::fs::write(root.join("app.js"), "// app").unwrap();
    std::fs::write(root.join("sub").join("index.html"), "<html>sub</html>").unwrap();
    std::fs::write(root.join(".secret"), "token").unwrap();
    std::fs::write(dir.join("outside.txt"), "outside").unwrap();
    std::os::unix::fs::symlink(dir.join("outside.txt"), root.join("out.txt")).unwrap();
    std::os::unix::fs::symlink(root.join("app.js"), root.join("alias.js")).unwrap();
    assert!(
        std::process::Command::new("mkfifo")
            .arg(root.join("pipe"))
            .status()
            .unwrap()
            .success()
    );
    let server = TestServer::start(mambatalk_server::Config {
        web_root: Some(root.clone()),
        ..test_config()
    })
    .await;
    let get = |path: &'static str| {
        let addr = server.addr;
        async move {
            tokio::time::timeout(Duration::from_secs(10), http_get(&addr, path))
                .await
                .unwrap_or_else(|_| panic!("GET {path} hung"))
        }
    };
    for (path, code) in [
        ("/", 200),
        ("/index.html", 200),
        ("/app.js", 200),
        ("/sub/", 200),
        ("/alias.js", 200),
        ("/.secret", 404),
        ("/%2esecret", 404),
        ("/out.txt", 404),
        ("/../outside.txt", 404),
        ("/sub/..%2f..%2foutside.txt", 404),
        ("/pipe", 404),
        ("/missing.js", 404),
    ] {
        let r = get(path).await;
        assert_eq!(
            status(&r),
            code,
            "GET {path}: {}",
            r.lines().next().unwrap_or("")
        );
    }
    assert!(get("/").await.contains("<html>index</html>"));
    assert!(!get("/out.txt").await.contains("outside"));
    // Routes are untouched by the guard.
    assert_eq!(status(&get("/health").await), 200);
    assert_eq!(status(&get("/v1/models").await), 200);
    server.shutdown().await.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
