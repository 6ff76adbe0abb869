//! Writing a LeRobot v3.0 dataset directory: parquet data, episodes and tasks in the layout pyarrow and
//! pandas write, `meta/stats.json` and `meta/info.json`.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use indexmap::IndexMap;
use maq::{Feature, FeatureKind};
use parquet::basic::{Compression, LogicalType, Repetition, Type as Physical};
use parquet::data_type::{ByteArray, ByteArrayType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::Type;
use serde::Serialize;

use super::{fill_template, invalid, lerobot_kind, InfoFeature, DATA_PATH, FRAME_COLUMNS, INFO, TASKS};
use crate::{compute_stats, frame_png, EpisodeDataset, Error, FrameValues, Result};

/// One column of a row group, in the types LeRobot's files use.
enum Column {
    /// Fixed-length `list<float>` (state, action).
    F32List(Vec<f32>, usize),
    F32(Vec<f32>),
    I64(Vec<i64>),
    /// png files in `{bytes, path}` structs, as Hugging Face `datasets.Image()` stores them.
    Image(Vec<Vec<u8>>),
    Str(Vec<String>),
    StrList(Vec<Vec<String>>),
}

fn leaf(name: &str, physical: Physical, logical: Option<LogicalType>) -> Arc<Type> {
    Arc::new(
        Type::primitive_type_builder(name, physical)
            .with_repetition(Repetition::OPTIONAL)
            .with_logical_type(logical)
            .build()
            .expect("valid leaf"),
    )
}

/// The three-level LIST layout pyarrow writes: `optional group name (LIST) { repeated group list { element } }`.
fn list(name: &str, element: Arc<Type>) -> Arc<Type> {
    let items =
        Type::group_type_builder("list").with_repetition(Repetition::REPEATED).with_fields(vec![element]).build().expect("valid list");
    Arc::new(
        Type::group_type_builder(name)
            .with_repetition(Repetition::OPTIONAL)
            .with_logical_type(Some(LogicalType::List))
            .with_fields(vec![Arc::new(items)])
            .build()
            .expect("valid list"),
    )
}

impl Column {
    fn schema(&self, name: &str) -> Arc<Type> {
        match self {
            Column::F32List(..) => list(name, leaf("element", Physical::FLOAT, None)),
            Column::F32(_) => leaf(name, Physical::FLOAT, None),
            Column::I64(_) => leaf(name, Physical::INT64, None),
            Column::Image(_) => Arc::new(
                Type::group_type_builder(name)
                    .with_repetition(Repetition::OPTIONAL)
                    .with_fields(vec![
                        leaf("bytes", Physical::BYTE_ARRAY, None),
                        leaf("path", Physical::BYTE_ARRAY, Some(LogicalType::String)),
                    ])
                    .build()
                    .expect("valid struct"),
            ),
            Column::Str(_) => leaf(name, Physical::BYTE_ARRAY, Some(LogicalType::String)),
            Column::StrList(_) => list(name, leaf("element", Physical::BYTE_ARRAY, Some(LogicalType::String))),
        }
    }
}

fn parquet_err(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> Error + '_ {
    move |e| invalid(format!("{}: cannot write parquet: {e}", path.display()))
}

/// Writes a parquet file, one row group per item of `groups` (all with the columns of `names`).
fn write_parquet(path: &Path, names: &[String], groups: impl Iterator<Item = Result<Vec<Column>>>, metadata: Vec<KeyValue>) -> Result<()> {
    let err = parquet_err(path);
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| invalid(format!("{}: {e}", parent.display())))?;
    }
    let file = File::create(path).map_err(|e| invalid(format!("{}: cannot create: {e}", path.display())))?;
    let props = Arc::new(WriterProperties::builder().set_compression(Compression::SNAPPY).set_key_value_metadata(Some(metadata)).build());
    let mut writer: Option<SerializedFileWriter<File>> = None;
    let mut file = Some(file);
    for columns in groups {
        let columns = columns?;
        if writer.is_none() {
            let fields = names.iter().zip(&columns).map(|(n, c)| c.schema(n)).collect();
            let schema = Type::group_type_builder("schema").with_fields(fields).build().map_err(&err)?;
            writer = Some(SerializedFileWriter::new(file.take().expect("file taken once"), Arc::new(schema), props.clone()).map_err(&err)?);
        }
        let mut group = writer.as_mut().expect("writer").next_row_group().map_err(&err)?;
        for column in &columns {
            // Definition levels: 1 = value present in a flat optional column; 3 = element present in a LIST
            // (list, repeated group, element all defined); 2 = struct field present. Repetition level 0 starts a row.
            match column {
                Column::F32List(values, n) => {
                    let rows = values.len() / n;
                    let rep: Vec<i16> = (0..rows).flat_map(|_| (0..*n).map(|k| (k > 0) as i16)).collect();
                    write_leaf::<FloatType>(&mut group, values, &vec![3; values.len()], Some(&rep), &err)?;
                }
                Column::F32(values) => write_leaf::<FloatType>(&mut group, values, &vec![1; values.len()], None, &err)?,
                Column::I64(values) => write_leaf::<Int64Type>(&mut group, values, &vec![1; values.len()], None, &err)?,
                Column::Image(pngs) => {
                    let bytes: Vec<ByteArray> = pngs.iter().map(|p| ByteArray::from(p.clone())).collect();
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &vec![2; bytes.len()], None, &err)?;
                    // path: null in every row (the struct is present, the field is not).
                    write_leaf::<ByteArrayType>(&mut group, &[], &vec![1; bytes.len()], None, &err)?;
                }
                Column::Str(values) => {
                    let bytes: Vec<ByteArray> = values.iter().map(|s| ByteArray::from(s.as_str())).collect();
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &vec![1; bytes.len()], None, &err)?;
                }
                Column::StrList(rows) => {
                    let (mut bytes, mut def, mut rep) = (Vec::new(), Vec::new(), Vec::new());
                    for row in rows {
                        if row.is_empty() {
                            // An empty (non-null) list: defined to the list level only.
                            def.push(1);
                            rep.push(0);
                        }
                        for (k, s) in row.iter().enumerate() {
                            bytes.push(ByteArray::from(s.as_str()));
                            def.push(3);
                            rep.push((k > 0) as i16);
                        }
                    }
                    write_leaf::<ByteArrayType>(&mut group, &bytes, &def, Some(&rep), &err)?;
                }
            }
        }
        group.close().map_err(&err)?;
    }
    writer.ok_or_else(|| invalid(format!("{}: nothing to write", path.display())))?.close().map_err(&err)?;
    Ok(())
}

fn write_leaf<T: parquet::data_type::DataType>(
    group: &mut parquet::file::writer::SerializedRowGroupWriter<'_, File>,
    values: &[T::T],
    def: &[i16],
    rep: Option<&[i16]>,
    err: &impl Fn(parquet::errors::ParquetError) -> Error,
) -> Result<()> {
    let mut column = group.next_column().map_err(err)?.ok_or_else(|| invalid("parquet schema has fewer columns than written"))?;
    column.typed::<T>().write_batch(values, Some(def), rep).map_err(err)?;
    column.close().map_err(err)
}

/// LeRobot's entry for a maq feature: images height × width × channels, vectors 1-D float32.
fn info_feature(f: &Feature) -> Result<InfoFeature> {
    if lerobot_kind(&f.name, if f.kind == FeatureKind::Visual { "image" } else { "float32" }) != Some(f.kind) {
        let hint = match f.kind {
            FeatureKind::Action => "action",
            FeatureKind::State => "observation.state",
            FeatureKind::Env => "observation.environment_state",
            _ => "observation.images.<camera>",
        };
        return Err(invalid(format!("feature '{}' ({:?}) would not read back as {:?}: LeRobot names it '{hint}'", f.name, f.kind, f.kind)));
    }
    if f.shape.contains(&0) {
        return Err(invalid(format!("feature '{}' has shape {:?}: LeRobot features hold at least one value", f.name, f.shape)));
    }
    match f.kind {
        FeatureKind::Visual if f.shape.len() == 3 && f.shape[0] == 3 => Ok(InfoFeature {
            dtype: "image".into(),
            shape: vec![f.shape[1], f.shape[2], 3],
            names: Some(serde_json::json!(["height", "width", "channels"])),
        }),
        FeatureKind::Visual => Err(invalid(format!("camera '{}' has shape {:?}; LeRobot images are RGB (3, H, W)", f.name, f.shape))),
        _ if f.shape.len() == 1 => Ok(InfoFeature { dtype: "float32".into(), shape: f.shape.clone(), names: None }),
        _ => Err(invalid(format!("feature '{}' has shape {:?}; LeRobot vectors are 1-D", f.name, f.shape))),
    }
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).expect("json serializes");
    std::fs::write(path, text).map_err(|e| invalid(format!("{}: cannot write: {e}", path.display())))
}

/// Writes `dataset` as a LeRobot v3.0 dataset directory at `dir` (which must not exist): cameras as dtype
/// image (png in parquet), one data file with a row group per episode, `meta/stats.json` from
/// [`compute_stats`]. The directory is built beside `dir` and renamed into place, so a failure leaves nothing.
/// Language features are not written: the episode's task carries the instruction.
pub fn write_lerobot(dir: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    if dir.exists() {
        return Err(invalid(format!("{}: already exists; remove it or choose another output", dir.display())));
    }
    let name = dir.file_name().ok_or_else(|| invalid(format!("{}: not a directory name", dir.display())))?;
    let tmp = dir.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = write_into(&tmp, dataset)
        .and_then(|()| std::fs::rename(&tmp, dir).map_err(|e| invalid(format!("{}: cannot move into place: {e}", dir.display()))));
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}

fn write_into(root: &Path, dataset: &dyn EpisodeDataset) -> Result<()> {
    std::fs::create_dir_all(root.join("meta")).map_err(|e| invalid(format!("{}: {e}", root.display())))?;
    let features: Vec<&Feature> = dataset.features().iter().filter(|f| f.kind != FeatureKind::Language).collect();
    let mut info_features = IndexMap::new();
    for f in &features {
        info_features.insert(f.name.clone(), info_feature(f)?);
    }
    let frame_column = |dtype: &str| InfoFeature { dtype: dtype.into(), shape: vec![1], names: None };
    info_features.insert("timestamp".into(), frame_column("float32"));
    for c in &FRAME_COLUMNS[1..] {
        info_features.insert(c.to_string(), frame_column("int64"));
    }

    // Tasks in order of first appearance; an episode without one gets the empty task.
    let mut tasks: IndexMap<String, i64> = IndexMap::new();
    let mut lengths = Vec::new();
    for e in 0..dataset.num_episodes() {
        let next = tasks.len() as i64;
        tasks.entry(dataset.episode_task(e)?.unwrap_or_default()).or_insert(next);
        lengths.push(dataset.episode_frames(e)?);
    }
    if lengths.is_empty() {
        return Err(invalid("the dataset has no episodes"));
    }
    let fps = dataset.fps();

    // Data: one file, a row group per episode.
    let mut names: Vec<String> = features.iter().map(|f| f.name.clone()).collect();
    names.extend(FRAME_COLUMNS.iter().map(|c| c.to_string()));
    let data_path = root.join(fill_template(DATA_PATH, &[("chunk_index", 0), ("file_index", 0)], &[])?);
    let mut first_index = 0i64;
    let groups = (0..dataset.num_episodes()).map(|e| -> Result<Vec<Column>> {
        let ep = dataset.episode(e)?;
        let n = ep.frames;
        let mut columns = Vec::new();
        for f in &features {
            let values = ep.values_of(&f.name).map_err(|m| invalid(format!("episode {e}: {m}")))?;
            columns.push(if f.kind == FeatureKind::Visual {
                Column::Image((0..n).map(|k| frame_png(values, k, &f.shape)).collect::<Result<_>>()?)
            } else {
                let v: Vec<f32> = match values {
                    FrameValues::F32(v) => v.clone(),
                    FrameValues::U8(v) => v.iter().map(|x| *x as f32).collect(),
                };
                // LeRobot stores shape-[1] features as plain numbers (datasets.Value), longer ones as lists.
                if f.shape == [1] {
                    Column::F32(v)
                } else {
                    Column::F32List(v, f.shape[0])
                }
            });
        }
        let task = tasks[&ep.task.clone().unwrap_or_default()];
        columns.push(Column::F32((0..n).map(|k| (k as f64 / fps) as f32).collect()));
        columns.push(Column::I64((0..n as i64).collect()));
        columns.push(Column::I64(vec![e as i64; n]));
        columns.push(Column::I64((first_index..first_index + n as i64).collect()));
        columns.push(Column::I64(vec![task; n]));
        first_index += n as i64;
        Ok(columns)
    });
    write_parquet(&data_path, &names, groups, vec![])?;

    // Episodes.
    let mut from = 0i64;
    let (mut index, mut ep_tasks, mut length, mut from_index, mut to_index) = (vec![], vec![], vec![], vec![], vec![]);
    for (e, n) in lengths.iter().enumerate() {
        index.push(e as i64);
        ep_tasks.push(vec![dataset.episode_task(e)?.unwrap_or_default()]);
        length.push(*n as i64);
        from_index.push(from);
        from += *n as i64;
        to_index.push(from);
    }
    let count = lengths.len();
    let episode_names: Vec<String> = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
        "dataset_to_index",
        "meta/episodes/chunk_index",
        "meta/episodes/file_index",
    ]
    .map(String::from)
    .to_vec();
    let columns = vec![
        Column::I64(index),
        Column::StrList(ep_tasks),
        Column::I64(length),
        Column::I64(vec![0; count]),
        Column::I64(vec![0; count]),
        Column::I64(from_index),
        Column::I64(to_index),
        Column::I64(vec![0; count]),
        Column::I64(vec![0; count]),
    ];
    write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), &episode_names, std::iter::once(Ok(columns)), vec![])?;

    // Tasks: pandas reads the task strings back as the frame's index through the `pandas` metadata.
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {}, "creator": {"library": "maq", "version": env!("CARGO_PKG_VERSION")}, "pandas_version": "2.2.3"
    });
    let task_columns = vec![Column::I64(tasks.values().copied().collect()), Column::Str(tasks.keys().cloned().collect())];
    write_parquet(
        &root.join(TASKS),
        &["task_index".to_string(), "__index_level_0__".to_string()],
        std::iter::once(Ok(task_columns)),
        vec![KeyValue::new("pandas".to_string(), pandas.to_string())],
    )?;

    // Statistics: per-channel image statistics are (C, 1, 1), nested as LeRobot writes them.
    let stats = compute_stats(dataset, &mut || {})?;
    let mut stats_json = serde_json::Map::new();
    let total: usize = lengths.iter().sum();
    for f in &features {
        let s = &stats[&f.name];
        let shaped = |v: &[f32]| -> serde_json::Value {
            if f.kind == FeatureKind::Visual {
                serde_json::json!(v.iter().map(|x| vec![vec![*x]]).collect::<Vec<_>>())
            } else {
                serde_json::json!(v)
            }
        };
        stats_json.insert(
            f.name.clone(),
            serde_json::json!({"mean": shaped(&s.mean), "std": shaped(&s.std), "min": shaped(&s.min), "max": shaped(&s.max),
                "q01": shaped(&s.q01), "q99": shaped(&s.q99), "count": [s.count]}),
        );
    }
    write_json(&root.join(super::STATS), &serde_json::Value::Object(stats_json))?;

    // LeRobot's fps is an integer where it can be.
    let fps_json = if fps.fract() == 0.0 { serde_json::json!(fps as i64) } else { serde_json::json!(fps) };
    // Serialized from a struct rather than a json! value, whose map would sort the features by name: their
    // order is the dataset's feature order.
    #[derive(Serialize)]
    struct InfoOut<'a> {
        codebase_version: &'a str,
        robot_type: Option<String>,
        total_episodes: usize,
        total_frames: usize,
        total_tasks: usize,
        chunks_size: usize,
        data_files_size_in_mb: usize,
        video_files_size_in_mb: usize,
        fps: serde_json::Value,
        splits: serde_json::Value,
        data_path: &'a str,
        video_path: Option<String>,
        features: IndexMap<String, InfoFeature>,
    }
    let info = InfoOut {
        codebase_version: "v3.0",
        robot_type: None,
        total_episodes: count,
        total_frames: total,
        total_tasks: tasks.len(),
        chunks_size: 1000,
        data_files_size_in_mb: 100,
        video_files_size_in_mb: 200,
        fps: fps_json,
        splits: serde_json::json!({"train": format!("0:{count}")}),
        data_path: DATA_PATH,
        video_path: None,
        features: info_features,
    };
    let text = serde_json::to_string_pretty(&info).expect("json serializes");
    std::fs::write(root.join(INFO), text).map_err(|e| invalid(format!("{}: cannot write: {e}", root.join(INFO).display())))
}
