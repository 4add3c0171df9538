//! The MovieLens loaders on small synthetic directories of both layouts, malformed files, and
//! (when it is on this machine) the real MovieLens-100K.

use anneal_recsys::data::{age_bucket, Layout, MovieLens};
use anneal_recsys::Catalog;
use std::path::Path;

fn genre_flags(on: &[usize]) -> String {
    (0..19)
        .map(|g| if on.contains(&g) { "1" } else { "0" })
        .collect::<Vec<_>>()
        .join("|")
}

/// A tiny ml-100k directory; `patch` edits a file's text before it is written.
fn write_100k(dir: &Path, patch: &dyn Fn(&str, String) -> String) {
    let genres: String = [
        "unknown",
        "Action",
        "Adventure",
        "Animation",
        "Children's",
        "Comedy",
        "Crime",
        "Documentary",
        "Drama",
        "Fantasy",
        "Film-Noir",
        "Horror",
        "Musical",
        "Mystery",
        "Romance",
        "Sci-Fi",
        "Thriller",
        "War",
        "Western",
    ]
    .iter()
    .enumerate()
    .map(|(i, g)| format!("{g}|{i}\n"))
    .collect();
    let files = [
        ("u.occupation", "other\ntechnician\nwriter\n".to_string()),
        ("u.genre", genres + "\n"),
        (
            "u.user",
            "1|24|M|technician|85711\n2|53|F|other|94043\n3|17|M|writer|32067\n".to_string(),
        ),
        (
            "u.item",
            format!(
                "1|Toy Story (1995)|01-Jan-1995||http://x|{}\n2|GoldenEye (1995)|01-Jan-1995||http://y|{}\n",
                genre_flags(&[3, 4, 5]),
                genre_flags(&[1, 2, 16])
            ),
        ),
        (
            "u.data",
            "1\t1\t5\t881250949\n2\t1\t3\t891717742\n3\t2\t4\t878887116\n1\t2\t1\t880606923\n"
                .to_string(),
        ),
    ];
    for (name, text) in files {
        std::fs::write(dir.join(name), patch(name, text)).unwrap();
    }
}

fn write_1m(dir: &Path, patch: &dyn Fn(&str, String) -> String) {
    let files = [
        ("users.dat", "1::F::1::10::48067\n2::M::56::16::70072\n".to_string()),
        (
            "movies.dat",
            "1::Toy Story (1995)::Animation|Children's|Comedy\n10::GoldenEye (1995)::Action|Adventure|Thriller\n"
                .to_string(),
        ),
        (
            "ratings.dat",
            "1::1::5::978300760\n2::10::3::978302109\n2::1::4::978301968\n".to_string(),
        ),
    ];
    for (name, text) in files {
        std::fs::write(dir.join(name), patch(name, text)).unwrap();
    }
}

fn same(_: &str, t: String) -> String {
    t
}

#[test]
fn loads_the_ml100k_layout() {
    let d = crate::util::tempdir().unwrap();
    write_100k(d.path(), &same);
    let ml = MovieLens::load(d.path()).unwrap();
    assert_eq!(ml.layout, Layout::Ml100k);
    assert_eq!(
        (ml.users.len(), ml.movies.len(), ml.ratings.len()),
        (3, 2, 4)
    );
    assert_eq!(ml.genres.len(), 19);
    assert_eq!(ml.occupations, vec!["other", "technician", "writer"]);
    let u = &ml.users[0];
    assert_eq!(
        (u.id, u.gender, u.age_bucket, u.occupation),
        (1, 1, 1, 1),
        "24 is 18-24"
    );
    assert_eq!(ml.users[2].age_bucket, 0, "17 is under 18");
    assert_eq!(ml.movies[1].genres, vec![1, 2, 16]);
    assert_eq!(
        (
            ml.ratings[2].user,
            ml.ratings[2].movie,
            ml.ratings[2].rating
        ),
        (2, 1, 4)
    );
    assert!((ml.positive_rate() - 0.5).abs() < 1e-12);
    let cat = Catalog::from_movielens(&ml);
    // gender(2) + age(7) + occupation(3) + 3 ids; genres(19) + 2 ids.
    assert_eq!((cat.users.n_cols(), cat.items.n_cols()), (15, 21));
    assert_eq!(cat.users.row(0), &[1, 2 + 1, 9 + 1, 12]);
    assert_eq!(cat.items.row(0), &[3, 4, 5, 19]);
}

#[test]
fn loads_the_ml1m_layout() {
    let d = crate::util::tempdir().unwrap();
    write_1m(d.path(), &same);
    let ml = MovieLens::load(d.path()).unwrap();
    assert_eq!(ml.layout, Layout::Ml1m);
    assert_eq!(
        (ml.users.len(), ml.movies.len(), ml.ratings.len()),
        (2, 2, 3)
    );
    assert_eq!(ml.genres.len(), 18);
    assert_eq!(ml.occupations.len(), 21);
    assert_eq!(
        (
            ml.users[1].gender,
            ml.users[1].age_bucket,
            ml.users[1].occupation
        ),
        (1, 6, 16)
    );
    // Movie id 10 is the second movie: ids are mapped to dense indices in file order.
    assert_eq!((ml.ratings[1].user, ml.ratings[1].movie), (1, 1));
    assert_eq!(ml.movies[1].genres, vec![0, 1, 15]);
    assert_eq!(ml.movies[0].title, "Toy Story (1995)");
    let cat = Catalog::from_movielens(&ml);
    assert_eq!(
        (cat.users.n_cols(), cat.items.n_cols()),
        (2 + 7 + 21 + 2, 18 + 2)
    );
}

fn err_100k(file: &'static str, from: &'static str, to: &'static str) -> String {
    let d = crate::util::tempdir().unwrap();
    write_100k(d.path(), &|name, t| {
        if name == file {
            assert!(t.contains(from), "the fixture has {from:?}");
            t.replacen(from, to, 1)
        } else {
            t
        }
    });
    MovieLens::load(d.path()).unwrap_err().to_string()
}

fn err_1m(file: &'static str, from: &'static str, to: &'static str) -> String {
    let d = crate::util::tempdir().unwrap();
    write_1m(d.path(), &|name, t| {
        if name == file {
            assert!(t.contains(from), "the fixture has {from:?}");
            t.replacen(from, to, 1)
        } else {
            t
        }
    });
    MovieLens::load(d.path()).unwrap_err().to_string()
}

#[test]
fn malformed_ml100k_files_name_the_file_and_line() {
    let e = err_100k("u.data", "2\t1\t3\t891717742", "2\t1\t3");
    assert!(
        e.contains("u.data:2: expected 4 tab-separated fields"),
        "{e}"
    );
    let e = err_100k("u.data", "3\t2\t4\t", "3\t2\t6\t");
    assert!(e.contains("u.data:3: rating 6 is outside 1..5"), "{e}");
    let e = err_100k("u.data", "3\t2\t4\t", "3\t2\t0\t");
    assert!(e.contains("u.data:3: rating 0 is outside 1..5"), "{e}");
    let e = err_100k("u.data", "1\t2\t1\t", "99\t2\t1\t");
    assert!(e.contains("u.data:4: user id 99 is not in u.user"), "{e}");
    let e = err_100k("u.data", "1\t2\t1\t", "1\t7\t1\t");
    assert!(e.contains("u.data:4: movie id 7 is not in u.item"), "{e}");
    let e = err_100k("u.data", "2\t1\t3\t", "2\tx1\t3\t");
    assert!(e.contains("u.data:2: movie id `x1` is not a number"), "{e}");
    let e = err_100k("u.user", "2|53|F|other|94043", "2|53|F|other");
    assert!(e.contains("u.user:2: expected 5 |-separated fields"), "{e}");
    let e = err_100k("u.user", "2|53|F|other", "2|fifty|F|other");
    assert!(e.contains("u.user:2: age `fifty` is not a number"), "{e}");
    let e = err_100k("u.user", "2|53|F|other", "2|53|F|pilot");
    assert!(
        e.contains("u.user:2: occupation `pilot` is not in u.occupation"),
        "{e}"
    );
    let e = err_100k("u.user", "3|17|M|", "3|17|X|");
    assert!(e.contains("u.user:3: gender `X` is neither M nor F"), "{e}");
    let e = err_100k("u.user", "3|17|M|", "1|17|M|");
    assert!(e.contains("u.user:3: user id 1 appears twice"), "{e}");
    let e = err_100k("u.item", "|http://y|0|", "|http://y|");
    assert!(
        e.contains("u.item:2: expected 24 |-separated fields"),
        "{e}"
    );
    let e = err_100k("u.item", "|http://y|0|", "|http://y|2|");
    assert!(
        e.contains("u.item:2: genre flag 1 is `2`, not 0 or 1"),
        "{e}"
    );
    // Every message names the file by its path.
    assert!(e.contains("/u.item:2:"), "{e}");
}

#[test]
fn malformed_ml1m_files_name_the_file_and_line() {
    let e = err_1m("ratings.dat", "2::10::3::", "2::7::3::");
    assert!(
        e.contains("ratings.dat:2: movie id 7 is not in movies.dat"),
        "{e}"
    );
    let e = err_1m("ratings.dat", "2::10::3::978302109", "2::10::3");
    assert!(
        e.contains("ratings.dat:2: expected 4 ::-separated fields"),
        "{e}"
    );
    let e = err_1m("ratings.dat", "2::1::4::", "2::1::9::");
    assert!(e.contains("ratings.dat:3: rating 9 is outside 1..5"), "{e}");
    let e = err_1m("ratings.dat", "2::1::4::", "2::1::four::");
    assert!(
        e.contains("ratings.dat:3: rating `four` is not a number"),
        "{e}"
    );
    let e = err_1m("users.dat", "2::M::56::", "2::M::57::");
    assert!(e.contains("users.dat:2: age code 57 is not one of"), "{e}");
    let e = err_1m("users.dat", "2::M::56::16::", "2::M::56::21::");
    assert!(
        e.contains("users.dat:2: occupation code 21 is outside 0..=20"),
        "{e}"
    );
    let e = err_1m("users.dat", "1::F::1::10::48067", "1::F::1");
    assert!(
        e.contains("users.dat:1: expected 5 ::-separated fields"),
        "{e}"
    );
    let e = err_1m("movies.dat", "Action|Adventure", "Action|Adventur");
    assert!(e.contains("movies.dat:2: unknown genre `Adventur`"), "{e}");
    let e = err_1m("movies.dat", "10::GoldenEye (1995)::", "10::");
    assert!(
        e.contains("movies.dat:2: expected 3 ::-separated fields"),
        "{e}"
    );
}

#[test]
fn unknown_layouts_and_missing_files_are_refused() {
    let d = crate::util::tempdir().unwrap();
    let e = MovieLens::load(d.path()).unwrap_err().to_string();
    assert!(e.contains("neither an ml-100k directory"), "{e}");
    let e = MovieLens::load(&d.path().join("nope"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a directory"), "{e}");
    write_1m(d.path(), &same);
    std::fs::remove_file(d.path().join("movies.dat")).unwrap();
    let e = MovieLens::load(d.path()).unwrap_err().to_string();
    assert!(e.contains("movies.dat: missing"), "{e}");
    let d = crate::util::tempdir().unwrap();
    write_100k(d.path(), &|n, t| {
        if n == "u.data" {
            "\n".into()
        } else {
            t
        }
    });
    let e = MovieLens::load(d.path()).unwrap_err().to_string();
    assert!(e.contains("u.data: holds no ratings"), "{e}");
}

#[test]
fn age_buckets_follow_ml1m_codes() {
    let b: Vec<u8> = [1, 17, 18, 24, 25, 34, 35, 44, 45, 49, 50, 55, 56, 90]
        .iter()
        .map(|&a| age_bucket(a))
        .collect();
    assert_eq!(b, vec![0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6]);
}

/// MovieLens-100K itself, when it is on this machine (its licence forbids shipping it).
#[test]
fn real_ml100k_counts_when_present() {
    let dir = Path::new("/work/shared/data/ml-100k");
    if !dir.join("u.data").is_file() {
        eprintln!("skipped: {} is not here", dir.display());
        return;
    }
    let ml = MovieLens::load(dir).unwrap();
    assert_eq!(ml.layout, Layout::Ml100k);
    assert_eq!(ml.users.len(), 943);
    assert_eq!(ml.movies.len(), 1682);
    assert_eq!(ml.ratings.len(), 100_000);
    assert_eq!(ml.occupations.len(), 21);
    assert_eq!(ml.genres.len(), 19);
    let p = ml.positive_rate();
    assert!((p - 0.55375).abs() < 1e-9, "{p}");
}
