//! MovieLens loaders: the ml-100k layout (`u.data`, `u.user`, `u.item`, optional
//! `u.occupation` and `u.genre`) and the ml-1m layout (`ratings.dat`, `users.dat`,
//! `movies.dat`), read from a directory the user names. The data is never copied anywhere:
//! its licence forbids redistribution.
//!
//! Both layouts end in one [`MovieLens`]: users with gender, an age bucket (ML-1M's seven
//! codes 1, 18, 25, 35, 45, 50, 56; ML-100K's numeric ages are bucketed the same way) and an
//! occupation index; movies with their genre indices; ratings 1..5 by dense user and movie
//! index (in file order). Malformed input is an error naming the file and the line.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// What can go wrong reading a MovieLens directory.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    #[error(
        "{} is neither an ml-100k directory (u.data, u.user, u.item) nor an ml-1m directory \
         (ratings.dat, users.dat, movies.dat)",
        dir.display()
    )]
    UnknownLayout { dir: PathBuf },
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
}

/// Which of the two on-disk layouts a directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Layout {
    #[serde(rename = "ml-100k")]
    Ml100k,
    #[serde(rename = "ml-1m")]
    Ml1m,
}

impl std::fmt::Display for Layout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Layout::Ml100k => "ml-100k",
            Layout::Ml1m => "ml-1m",
        })
    }
}

/// ML-1M's age codes; an age bucket is an index into this list.
pub const AGE_CODES: [u32; 7] = [1, 18, 25, 35, 45, 50, 56];

/// ML-1M's 18 genres, in the order of its README (a genre index points into this list).
pub const ML1M_GENRES: [&str; 18] = [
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
];

/// ML-1M's occupations, codes 0..=20.
pub const ML1M_OCCUPATIONS: usize = 21;

/// ML-100K's 19 genre flags when `u.genre` is absent.
pub const ML100K_GENRES: [&str; 19] = [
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
];

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct User {
    /// The id in the files.
    pub id: u32,
    /// 0 = F, 1 = M.
    pub gender: u8,
    /// Index into [`AGE_CODES`].
    pub age_bucket: u8,
    /// Index into [`MovieLens::occupations`].
    pub occupation: u16,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Movie {
    /// The id in the files.
    pub id: u32,
    pub title: String,
    /// Indices into [`MovieLens::genres`].
    pub genres: Vec<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rating {
    /// Dense user index (into [`MovieLens::users`]).
    pub user: u32,
    /// Dense movie index (into [`MovieLens::movies`]).
    pub movie: u32,
    /// 1..=5.
    pub rating: u8,
}

impl Rating {
    /// The paper's binary feedback: a rating of 4 or 5 is positive.
    pub fn positive(&self) -> bool {
        self.rating >= 4
    }
}

/// One MovieLens data set, either layout.
#[derive(Debug, Clone)]
pub struct MovieLens {
    pub layout: Layout,
    pub dir: PathBuf,
    pub users: Vec<User>,
    pub movies: Vec<Movie>,
    pub ratings: Vec<Rating>,
    pub occupations: Vec<String>,
    pub genres: Vec<String>,
}

impl MovieLens {
    /// Reads `dir`, recognising its layout by the ratings file it holds.
    pub fn load(dir: &Path) -> Result<Self, DataError> {
        if !dir.is_dir() {
            return Err(DataError::Invalid {
                path: dir.to_path_buf(),
                msg: "not a directory".into(),
            });
        }
        if dir.join("u.data").is_file() {
            load_100k(dir)
        } else if dir.join("ratings.dat").is_file() {
            load_1m(dir)
        } else {
            Err(DataError::UnknownLayout {
                dir: dir.to_path_buf(),
            })
        }
    }

    /// Fraction of ratings that are positive (≥ 4).
    pub fn positive_rate(&self) -> f64 {
        let p = self.ratings.iter().filter(|r| r.positive()).count();
        p as f64 / self.ratings.len().max(1) as f64
    }
}

/// The age bucket (index into [`AGE_CODES`]) of a numeric age, with ML-1M's boundaries:
/// under 18, 18-24, 25-34, 35-44, 45-49, 50-55, 56+.
pub fn age_bucket(age: u32) -> u8 {
    match age {
        0..=17 => 0,
        18..=24 => 1,
        25..=34 => 2,
        35..=44 => 3,
        45..=49 => 4,
        50..=55 => 5,
        _ => 6,
    }
}

/// The lines of a file, numbered from 1, blank lines skipped. Bytes that are not UTF-8 (the
/// MovieLens item files are Latin-1) are replaced, which only touches titles.
fn lines(path: &Path) -> Result<Vec<(usize, String)>, DataError> {
    let bytes = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let text = String::from_utf8_lossy(&bytes);
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r').to_string()))
        .filter(|(_, l)| !l.trim().is_empty())
        .collect())
}

struct Ctx<'a> {
    path: &'a Path,
    line: usize,
}

impl Ctx<'_> {
    fn err(&self, msg: impl Into<String>) -> DataError {
        DataError::Parse {
            path: self.path.to_path_buf(),
            line: self.line,
            msg: msg.into(),
        }
    }
    fn fields<'l>(
        &self,
        line: &'l str,
        sep: &str,
        want: usize,
        what: &str,
    ) -> Result<Vec<&'l str>, DataError> {
        let f: Vec<&str> = if sep == "\t" {
            line.split_whitespace().collect()
        } else {
            line.split(sep).collect()
        };
        if f.len() != want {
            let sep_name = if sep == "\t" { "tab" } else { sep };
            return Err(self.err(format!(
                "expected {want} {sep_name}-separated fields ({what}), found {}",
                f.len()
            )));
        }
        Ok(f)
    }
    fn num(&self, s: &str, what: &str) -> Result<u32, DataError> {
        s.trim()
            .parse::<u32>()
            .map_err(|_| self.err(format!("{what} `{s}` is not a number")))
    }
    fn gender(&self, s: &str) -> Result<u8, DataError> {
        match s.trim() {
            "F" | "f" => Ok(0),
            "M" | "m" => Ok(1),
            g => Err(self.err(format!("gender `{g}` is neither M nor F"))),
        }
    }
    fn rating(&self, s: &str) -> Result<u8, DataError> {
        let r = self.num(s, "rating")?;
        if !(1..=5).contains(&r) {
            return Err(self.err(format!("rating {r} is outside 1..5")));
        }
        Ok(r as u8)
    }
}

fn need(path: &Path) -> Result<(), DataError> {
    if path.is_file() {
        Ok(())
    } else {
        Err(DataError::Invalid {
            path: path.to_path_buf(),
            msg: "missing (the layout needs it)".into(),
        })
    }
}

fn insert_id(map: &mut HashMap<u32, u32>, id: u32, ctx: &Ctx, what: &str) -> Result<(), DataError> {
    let next = map.len() as u32;
    if map.insert(id, next).is_some() {
        return Err(ctx.err(format!("{what} id {id} appears twice")));
    }
    Ok(())
}

fn ratings(
    path: &Path,
    sep: &str,
    users: &HashMap<u32, u32>,
    movies: &HashMap<u32, u32>,
    user_file: &str,
    movie_file: &str,
) -> Result<Vec<Rating>, DataError> {
    let mut out = Vec::new();
    for (line, text) in lines(path)? {
        let ctx = Ctx { path, line };
        let f = ctx.fields(&text, sep, 4, "user, movie, rating, timestamp")?;
        let uid = ctx.num(f[0], "user id")?;
        let mid = ctx.num(f[1], "movie id")?;
        let rating = ctx.rating(f[2])?;
        ctx.num(f[3], "timestamp")?;
        let user = *users
            .get(&uid)
            .ok_or_else(|| ctx.err(format!("user id {uid} is not in {user_file}")))?;
        let movie = *movies
            .get(&mid)
            .ok_or_else(|| ctx.err(format!("movie id {mid} is not in {movie_file}")))?;
        out.push(Rating {
            user,
            movie,
            rating,
        });
    }
    if out.is_empty() {
        return Err(DataError::Invalid {
            path: path.to_path_buf(),
            msg: "holds no ratings".into(),
        });
    }
    Ok(out)
}

fn load_100k(dir: &Path) -> Result<MovieLens, DataError> {
    let (data, user_p, item_p) = (dir.join("u.data"), dir.join("u.user"), dir.join("u.item"));
    need(&user_p)?;
    need(&item_p)?;

    // Occupations: u.occupation's order when present, else first seen in u.user.
    let occ_p = dir.join("u.occupation");
    let listed = occ_p.is_file();
    let mut occupations: Vec<String> = Vec::new();
    if listed {
        for (_, l) in lines(&occ_p)? {
            occupations.push(l.trim().to_string());
        }
    }
    let genre_p = dir.join("u.genre");
    let genres: Vec<String> = if genre_p.is_file() {
        let mut g = Vec::new();
        for (line, l) in lines(&genre_p)? {
            let ctx = Ctx {
                path: &genre_p,
                line,
            };
            let f = ctx.fields(&l, "|", 2, "name|index")?;
            let i = ctx.num(f[1], "genre index")?;
            if i as usize != g.len() {
                return Err(ctx.err(format!("genre index {i}, expected {}", g.len())));
            }
            g.push(f[0].to_string());
        }
        g
    } else {
        ML100K_GENRES.iter().map(|s| s.to_string()).collect()
    };

    let mut user_ids = HashMap::new();
    let mut users = Vec::new();
    for (line, l) in lines(&user_p)? {
        let ctx = Ctx {
            path: &user_p,
            line,
        };
        let f = ctx.fields(&l, "|", 5, "id|age|gender|occupation|zip")?;
        let id = ctx.num(f[0], "user id")?;
        let age = ctx.num(f[1], "age")?;
        let gender = ctx.gender(f[2])?;
        let name = f[3].trim();
        let occupation = match occupations.iter().position(|o| o == name) {
            Some(i) => i,
            None if listed => {
                return Err(ctx.err(format!("occupation `{name}` is not in u.occupation")))
            }
            None => {
                occupations.push(name.to_string());
                occupations.len() - 1
            }
        };
        insert_id(&mut user_ids, id, &ctx, "user")?;
        users.push(User {
            id,
            gender,
            age_bucket: age_bucket(age),
            occupation: occupation as u16,
        });
    }

    let mut movie_ids = HashMap::new();
    let mut movies = Vec::new();
    let n_g = genres.len();
    for (line, l) in lines(&item_p)? {
        let ctx = Ctx {
            path: &item_p,
            line,
        };
        let f = ctx.fields(
            &l,
            "|",
            5 + n_g,
            &format!("id|title|date|video date|url|{n_g} genre flags"),
        )?;
        let id = ctx.num(f[0], "movie id")?;
        let mut g = Vec::new();
        for (k, flag) in f[5..].iter().enumerate() {
            match flag.trim() {
                "0" => {}
                "1" => g.push(k as u8),
                x => return Err(ctx.err(format!("genre flag {} is `{x}`, not 0 or 1", k + 1))),
            }
        }
        insert_id(&mut movie_ids, id, &ctx, "movie")?;
        movies.push(Movie {
            id,
            title: f[1].to_string(),
            genres: g,
        });
    }
    let ratings = ratings(&data, "\t", &user_ids, &movie_ids, "u.user", "u.item")?;
    Ok(MovieLens {
        layout: Layout::Ml100k,
        dir: dir.to_path_buf(),
        users,
        movies,
        ratings,
        occupations,
        genres,
    })
}

fn load_1m(dir: &Path) -> Result<MovieLens, DataError> {
    let (data, user_p, movie_p) = (
        dir.join("ratings.dat"),
        dir.join("users.dat"),
        dir.join("movies.dat"),
    );
    need(&user_p)?;
    need(&movie_p)?;
    let mut user_ids = HashMap::new();
    let mut users = Vec::new();
    for (line, l) in lines(&user_p)? {
        let ctx = Ctx {
            path: &user_p,
            line,
        };
        let f = ctx.fields(&l, "::", 5, "UserID::Gender::Age::Occupation::Zip")?;
        let id = ctx.num(f[0], "user id")?;
        let gender = ctx.gender(f[1])?;
        let age = ctx.num(f[2], "age")?;
        let age_bucket = AGE_CODES
            .iter()
            .position(|&c| c == age)
            .ok_or_else(|| ctx.err(format!("age code {age} is not one of {AGE_CODES:?}")))?;
        let occ = ctx.num(f[3], "occupation")?;
        if occ as usize >= ML1M_OCCUPATIONS {
            return Err(ctx.err(format!("occupation code {occ} is outside 0..=20")));
        }
        insert_id(&mut user_ids, id, &ctx, "user")?;
        users.push(User {
            id,
            gender,
            age_bucket: age_bucket as u8,
            occupation: occ as u16,
        });
    }
    let mut movie_ids = HashMap::new();
    let mut movies = Vec::new();
    for (line, l) in lines(&movie_p)? {
        let ctx = Ctx {
            path: &movie_p,
            line,
        };
        let f: Vec<&str> = l.split("::").collect();
        if f.len() < 3 {
            return Err(ctx.err(format!(
                "expected 3 ::-separated fields (MovieID::Title::Genres), found {}",
                f.len()
            )));
        }
        let id = ctx.num(f[0], "movie id")?;
        let title = f[1..f.len() - 1].join("::");
        let mut g = Vec::new();
        let last = f[f.len() - 1].trim();
        if !last.is_empty() && last != "(no genres listed)" {
            for name in last.split('|') {
                let k = ML1M_GENRES
                    .iter()
                    .position(|&x| x == name.trim())
                    .ok_or_else(|| ctx.err(format!("unknown genre `{name}`")))?;
                if !g.contains(&(k as u8)) {
                    g.push(k as u8);
                }
            }
        }
        insert_id(&mut movie_ids, id, &ctx, "movie")?;
        movies.push(Movie {
            id,
            title,
            genres: g,
        });
    }
    let ratings = ratings(
        &data,
        "::",
        &user_ids,
        &movie_ids,
        "users.dat",
        "movies.dat",
    )?;
    Ok(MovieLens {
        layout: Layout::Ml1m,
        dir: dir.to_path_buf(),
        users,
        movies,
        ratings,
        occupations: (0..ML1M_OCCUPATIONS).map(|i| format!("code {i}")).collect(),
        genres: ML1M_GENRES.iter().map(|s| s.to_string()).collect(),
    })
}
