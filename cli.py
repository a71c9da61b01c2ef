"""The `conedata` command: thin click commands over the conedata library and the app."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import wraps
from typing import Any, cast

import click

from conedata import __version__
from conedata.roles import LABELER, ROLES
from conedata.split import SPLITS
from conedata.storage import InvalidKey, NotAStore, StoreError


def clear_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one-line messages, never a traceback: exit 2 for bad input (a
    store, file or value that cannot work), 1 for a failure of something that should have."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except StoreError as e:
            # The base StoreError is a store that cannot be opened as named (its URL, the
            # credentials, access, TLS): bad input like a missing folder (NotAStore).
            # StoreUnavailable, a lost condition or a missing object fail a store that works.
            bad = type(e) is StoreError or isinstance(e, (NotAStore, InvalidKey))
            raise (BadInput if bad else click.ClickException)(str(e)) from None
        except OSError as e:
            raise (BadInput if isinstance(e, BAD_PATHS) else click.ClickException)(
                f"{e.filename}: {(e.strerror or str(e)).lower()}" if e.filename
                else e.strerror or str(e)) from None
        except ValueError as e:  # a value or file that cannot work (schema.SchemaError too)
            raise BadInput(str(e)) from None

    return wrapper


# A path given that cannot be used as given (a disk that fails is not bad input).
BAD_PATHS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
             PermissionError)


class BadInput(click.ClickException):
    """A one-line error for input that cannot work (exit 2, no usage text)."""

    exit_code = 2


store_option = click.option(
    "--store",
    "store_url",
    default="./data",
    show_default=True,
    envvar="CONEDATA_STORE",
    help="Folder or s3://bucket/prefix.",
)
endpoint_option = click.option(
    "--endpoint-url",
    envvar=["CONEDATA_ENDPOINT_URL", "AWS_ENDPOINT_URL"],
    default=None,
    help="S3 endpoint (SeaweedFS, MinIO, moto); default: AWS.",
)


@click.group()
@click.version_option(__version__, prog_name="conedata")
def main() -> None:
    """Label cone keypoints and build datasets from them."""


@main.command()
@click.option("--out", default="data", show_default=True, help="Folder or s3://bucket/prefix.")
@click.option("--count", type=click.IntRange(1, 1_000_000), default=300, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--stereo", is_flag=True, help="Instead: rendered stereo frames of a track in the "
              "folder --out (left/ right/ calib.conf boxes/ truth.jsonl store/), for localize.")
@click.option("--frames", type=click.IntRange(1, 100_000), default=20, show_default=True,
              help="With --stereo: how many stereo frames.")
@endpoint_option
@clear_errors
def demo(out: str, count: int, seed: int, stereo: bool, frames: int,
         endpoint_url: str | None) -> None:
    """Write a demo store of synthetic cone crops: half labelled, a few rejected, the rest new."""
    import os

    from conedata import synth
    from conedata.storage import open_store
    from conedata.synth.demo import DemoError

    if stereo:
        from conedata.synth.stereo_demo import write_stereo_demo

        try:
            made = write_stereo_demo(out, frames, seed, workers=os.cpu_count() or 1)
            click.echo(f"stereo demo {out}: " + made.summary())
        except DemoError as e:
            raise BadInput(str(e)) from None
        return

    store = open_store(out, endpoint_url)
    try:  # into a new or empty store only: never beside another store's crops
        counts = synth.write_demo_store(store, count, seed, workers=os.cpu_count() or 1)
    except DemoError as e:
        raise BadInput(str(e)) from None
    kept = counts.pop("kept")
    words = {"labeled": "labelled", "unlabeled": "unlabelled"}  # the text's spelling, as elsewhere
    click.echo(f"demo store {out}, {count} crops: "
               + ", ".join(f"{v} {words.get(k, k)}" for k, v in counts.items())
               + (f"; {kept} files already there were left as they were" if kept else ""))
    click.echo(synth.HARD_CASE_RATES)


@main.command()
def schema() -> None:
    """Print the JSON Schema of the annotation file."""
    from conedata.schema import json_schema

    json.dump(json_schema(), sys.stdout, indent=2)
    click.echo()


# ---- the dataset pipeline: validate, build, copy, crop, report -----------------------------


@main.command()
@store_option
@endpoint_option
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the full report here.")
@click.option("--strict", is_flag=True, help="Exit 1 if any error is found.")
@clear_errors
def validate(store_url: str, endpoint_url: str | None, json_path: str | None, strict: bool) -> None:
    """Read every annotation and image; report problems by reason."""
    from conedata import validate as checks
    from conedata.problems import format_table
    from conedata.storage import open_store

    rep = checks.validate(open_store(store_url, endpoint_url, existing=True), progress=True)
    click.echo(format_table(rep))
    if json_path:
        with open(json_path, "w") as f:
            json.dump(rep, f, indent=2)
        click.echo(f"full report: {json_path}")
    if strict and rep["errors"]:
        raise SystemExit(1)


@main.command()
@store_option
@endpoint_option
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Release folder.")
# The settings are text here: BuildConfig's pydantic model checks flags and --config alike.
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False),
              help="JSON or TOML file of settings; flags override it.")
@click.option("--size", help="Output side in px (16-4096), 0 = native. [80]")
@click.option("--rotations", help="Clockwise rotations for augmented splits. [0,90,180,270]")
@click.option("--augment-splits", help="Splits that get rotations/jitter/mirror. [train]")
@click.option("--crop-jitter", help="Max margin cut off each side, fraction. [0]")
@click.option("--crop-variants", help="Jittered copies per crop, 0-20. [0]")
@click.option("--mirror/--no-mirror", default=None, help="Add mirrored copies (flip_idx). [no]")
@click.option("--split", help="train,val,test percentages. [70,20,10]")
@click.option("--salt", help="Split salt; changing it makes a new split. [conedata-v1]")
@click.option("--keypoints", help="all (six points) or stripe (the four stripe points). [all]")
@click.option("--drop", help="errors, or warnings to also drop implausible geometry. [errors]")
@click.option("--include-returned", is_flag=True, default=None,
              help="Also release labels a reviewer returned, before they are fixed.")
@click.option("--reviewed-only", is_flag=True, default=None,
              help="Release only labels a reviewer accepted.")
@click.option("--formats", help="Any of native,coco,yolo,legacy,npz. [all]")
@click.option("--compress/--no-compress", default=None,
              help="Deflate npz/: about 0.7 of its size on the demo, a slower build. [no]")
@click.option("--quality", help="JPEG quality, 1-100. [95]")
@click.option("--kaggle-id", help="OWNER/SLUG for dataset-metadata.json (needed to upload).")
@click.option("--license", "license_", help="Kaggle license name. [CC-BY-4.0]")
@click.option("--archive", help="zip: also write <out>.zip (needs --kaggle-id).")
@click.option("--workers", type=click.IntRange(0, 256), default=0, help="Processes; 0 = all cores.")
@click.option("--overwrite", is_flag=True, help="Replace the release already in --out (never a folder that is not a release).")
@clear_errors
def build(store_url: str, endpoint_url: str | None, out: str, config_file: str | None,
          workers: int, overwrite: bool, license_: str | None, **settings: Any) -> None:
    """Build a release: filter, split by source frame, augment, export."""
    from conedata.build import BuildConfig, BuildError, build
    from conedata.storage import open_store

    try:
        cfg = BuildConfig.load(config_file, license=license_, **settings)
        summary = build(open_store(store_url, endpoint_url, existing=True), out, cfg,
                        workers=workers, overwrite=overwrite, progress=True)
    except BuildError as e:
        raise BadInput(str(e)) from None
    click.echo(summary.table())


@main.command("copy")
@click.argument("src")
@click.argument("dst")
@endpoint_option
@click.option("--dst-endpoint-url", default=None, help="S3 endpoint of DST if it differs.")
@click.option("--prefix", default="", help="Copy only keys under this prefix.")
@click.option("--create-bucket", is_flag=True, help="Make DST's S3 bucket if it does not exist.")
@clear_errors
def copy_cmd(src: str, dst: str, endpoint_url: str | None, dst_endpoint_url: str | None,
             prefix: str, create_bucket: bool) -> None:
    """Copy store SRC to store DST (folder or s3://), skipping identical objects; what differs
    in DST is replaced only if that loses nothing (never a crop's pixels or newer labels)."""
    from tqdm import tqdm

    from conedata.copy import check_apart, copy
    from conedata.storage import S3Store, open_store

    source = open_store(src, endpoint_url, existing=True)
    target = open_store(dst, dst_endpoint_url or endpoint_url)
    check_apart(source, target)  # before the progress bar
    if create_bucket and isinstance(target, S3Store) and target.create_bucket():
        click.echo(f"made bucket {target.bucket} at {target.endpoint}")
    with tqdm(desc="copy", unit="obj") as bar:
        def listed(n: int) -> None:
            bar.total = n
            bar.refresh()

        result = copy(source, target, prefix=prefix, progress=bar.update, listed=listed)
    click.echo(result.summary())
    if result.failed:
        raise SystemExit(1)


@main.command("crop")
@click.argument("frames", type=click.Path(exists=True, file_okay=False))
@click.option("--labels", type=click.Choice(["yolo", "supervisely"]), required=True,
              help="YOLO txt beside/under labels/, or FSOCO's Supervisely img/ + ann/.")
@store_option
@endpoint_option
@click.option("--pad", type=click.FloatRange(0, 1), default=0.1, show_default=True,
              help="Margin added on each side, as a fraction of the box.")
@click.option("--classes", default=",".join(("blue_cone", "yellow_cone", "orange_cone",
              "large_orange_cone", "unknown_cone")), show_default=True,
              help="YOLO class ids in order, as FSOCO class names.")
@clear_errors
def crop_cmd(frames: str, labels: str, store_url: str, endpoint_url: str | None, pad: float,
             classes: str) -> None:
    """Cut cone crops out of camera FRAMES into the store."""
    from conedata.crop import crop_frames
    from conedata.storage import open_store

    stats = crop_frames(frames, labels, open_store(store_url, endpoint_url), pad=pad,
                        classes=classes.split(","), progress=True)
    click.echo(stats.summary())


@main.command("report")
@store_option
@endpoint_option
@click.option("--release", type=click.Path(exists=True, file_okay=False),
              help="Report on a release folder instead of a store.")
@click.option("--localization", type=click.Path(exists=True, dir_okay=False),
              help="Report on a `localize --truth --json` run instead.")
@click.option("--out", type=click.Path(dir_okay=False), default="report.html", show_default=True)
@clear_errors
def report_cmd(store_url: str, endpoint_url: str | None, release: str | None,
               localization: str | None, out: str) -> None:
    """Write a self-contained HTML report on a store, a release or a localization run."""
    from conedata import report
    from conedata.storage import open_store

    if localization:
        page, text = report.localization(localization, out)
        click.echo(text)
        click.echo(f"wrote {page}")
        return
    if release:
        data = report.from_release(release)
    else:
        from conedata.agreement import report as agreement
        from conedata.agreement import table

        store = open_store(store_url, endpoint_url, existing=True)
        data = report.from_store(store)
        data.agreement = agreement(store)
        click.echo(table(data.agreement))
    click.echo(f"wrote {report.write(data, out)}")


# ---- the quality loop: restore, gold, clean ------------------------------------------------


@main.command("restore")
@store_option
@endpoint_option
@click.argument("image")
@click.option("--revision", type=click.IntRange(0), help="The kept revision to put back [the last one replaced].")
@clear_errors
def restore_cmd(store_url: str, endpoint_url: str | None, image: str, revision: int | None) -> None:
    """Put a kept version of IMAGE's annotation back from history/ (the current one is kept)."""
    from conedata.labels import Conflict, HistoryError, restore
    from conedata.storage import open_store

    try:
        click.echo(restore(open_store(store_url, endpoint_url, existing=True), image,
                           revision).summary())
    except HistoryError as e:
        raise BadInput(str(e)) from None
    except Conflict as e:  # a save landed meanwhile: nothing was restored
        raise click.ClickException(e.message) from None


@main.group()
def gold() -> None:
    """Gold crops: labels known to be right, mixed into the labelers' queues unannounced."""


@gold.command("add")
@store_option
@endpoint_option
@click.option("--from-accepted", is_flag=True, help="Every reviewer-accepted labelled crop.")
@click.option("--from", "from_file", type=click.Path(exists=True, dir_okay=False),
              help="A file of crop names (their current label is right) or annotation JSON lines.")
@clear_errors
def gold_add(store_url: str, endpoint_url: str | None, from_accepted: bool,
             from_file: str | None) -> None:
    """Mark crops as gold (gold/<name>.json); existing gold labels are never replaced."""
    from conedata.labels import GoldError, add_gold
    from conedata.storage import open_store

    try:
        click.echo(add_gold(open_store(store_url, endpoint_url, existing=True), from_accepted=from_accepted,
                       from_file=from_file).summary())
    except GoldError as e:
        raise BadInput(str(e)) from None


@main.command("clean")
@store_option
@endpoint_option
@click.option("--rule", "rules", multiple=True,
              help="geometry, overlap:K, gold:K, model:K, duplicate, labeler:NAME, since:DATE "
                   "(repeat: a crop must match every rule).")
@click.option("--requeue", is_flag=True, help="Return each crop to its labeler (with a note).")
@click.option("--reject", "reject_reason", help="Mark each crop rejected with this reason.")
@click.option("--accept", is_flag=True, help="Record a review acceptance of each crop.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False),
              help="Write what was found (and done) as JSON here ('-': stdout).")
@clear_errors
def clean_cmd(store_url: str, endpoint_url: str | None, rules: tuple[str, ...], requeue: bool,
              reject_reason: str | None, accept: bool, json_path: str | None) -> None:
    """Find annotations by rules; a dry run unless --requeue, --reject REASON or --accept."""
    from conedata.clean import Action, CleanError, clean
    from conedata.storage import open_store

    actions = [a for a, on in (("requeue", requeue), ("reject", reject_reason is not None),
                               ("accept", accept)) if on]
    if len(actions) > 1:
        raise BadInput("pass at most one of --requeue, --reject REASON, --accept")
    try:
        result = clean(open_store(store_url, endpoint_url, existing=True), rules,
                       cast("Action | None", actions[0] if actions else None),
                       reason=reject_reason)
    except CleanError as e:
        raise BadInput(str(e)) from None
    click.echo(result.table())
    if json_path:
        text = json.dumps(result.as_json(), indent=2)
        if json_path == "-":
            click.echo(text)
        else:
            with open(json_path, "w") as f:
                f.write(text + "\n")
            click.echo(f"JSON: {json_path}")


# ---- the model: predict, train, evaluate, localize -----------------------------------------


@main.command()
@store_option
@endpoint_option
@click.option("--model", "model_dir", required=True, type=click.Path(exists=True, file_okay=False),
              help="A model folder (model.onnx).")
@click.option("--only", type=click.Choice(["unlabelled", "all"]), default="unlabelled",
              show_default=True, help="Which crops to pre-label.")
@click.option("--batch", type=click.IntRange(1, 4096), default=None,
              help="Crops per model run; memory grows with it (the default is as fast per crop "
                   "as larger batches).")
@clear_errors
def predict(store_url: str, endpoint_url: str | None, model_dir: str, only: str,
            batch: int | None) -> None:
    """Pre-label the store's crops with an ONNX model: predictions/<image>.json (resumable)."""
    from conedata import predict as prediction
    from conedata.storage import open_store

    with model_errors():
        store = open_store(store_url, endpoint_url, existing=True)  # mistyped: "does not exist"
        model = prediction.load_model(model_dir)
        summary = prediction.predict_store(store, model, only=only,
                                           batch=batch or prediction.BATCH)
    click.echo(summary.line(model.model_id))


@contextmanager
def model_errors() -> Iterator[None]:
    """A release, model or prediction that does not fit is bad input (exit 2)."""
    from conedata.dataset import ReleaseError
    from conedata.predict import ModelError

    try:
        yield
    except (ReleaseError, ModelError) as e:
        raise BadInput(str(e)) from None


@main.command()
@click.option("--release", required=True, type=click.Path(exists=True, file_okay=False),
              help="A release folder (npz or native).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Model folder.")
@click.option("--arch", type=click.Choice(["unet", "resnet"]), help="[unet]")
@click.option("--width", type=click.IntRange(1, 512),
              help="Channels of the first block; the paper's 64 is for a GPU. [12]")
@click.option("--epochs", type=click.IntRange(1, 10_000), help="[12]")
@click.option("--batch", type=click.IntRange(1, 4096), help="[32]")
@click.option("--lr", type=click.FloatRange(0, 1, min_open=True), help="AdamW's. [0.003]")
@click.option("--schedule", type=click.Choice(["cosine", "exponential"]),
              help="After a one-epoch warm-up: cosine to zero, or x --lr-decay per epoch. [cosine]")
@click.option("--lr-decay", type=click.FloatRange(0, 1, min_open=True),
              help="Per epoch, with --schedule exponential (the paper's 0.99). [0.99]")
@click.option("--weight-decay", type=click.FloatRange(0), help="AdamW's. [0.0001]")
@click.option("--loss", type=click.Choice(["l2", "l1", "smooth-l1"]),
              help="Position loss (plus the heatmap term): squared distance, L1, smooth L1. [l2]")
@click.option("--dropout", type=click.FloatRange(0, 1, max_open=True),
              help="UNet bottleneck / ResNet head. [0.3 UNet, 0 ResNet]")
@click.option("--best", type=click.Choice(["error", "loss"]),
              help="Keep the epoch of lowest val mean error (px) or val loss (the paper's). [error]")
@click.option("--patience", type=click.IntRange(1), help="Stop after N epochs without a better best.")
@click.option("--threads", type=click.IntRange(1, 256),
              help="CPU threads; the weights depend on it, so it is fixed and recorded. [2]")
@click.option("--seed", type=int, help="[0]")
@click.option("--keypoints", type=click.Choice(["all", "stripe", "6", "4"]),
              help="all (six points) or stripe (the four stripe points), as build's; 6 and 4 "
                   "too. [all]")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), help="[cpu]")
@click.option("--mirror/--no-mirror", default=None, help="Mirror half the crops on the fly. [yes]")
@click.option("--aug-truncate", type=click.FloatRange(0, 1), metavar="P",
              help="Share of crops cut 10-40 % at one edge, as a border box cuts a cone. [0]")
@click.option("--aug-shift", type=click.FloatRange(0, 1), metavar="P",
              help="Share of crops shifted up to 10 % of their size. [0]")
@click.option("--aug-scale", type=click.FloatRange(0, 1), metavar="P",
              help="Share of crops zoomed by 0.85-1.15. [0]")
@click.option("--aug-colour", type=click.FloatRange(0, 1), metavar="P",
              help="Share of crops with brightness, contrast, saturation, hue jittered. [0]")
@click.option("--resume", is_flag=True, help="Continue the training in --out from its last.pt.")
@click.option("--overwrite", is_flag=True, help="Replace the model already in --out.")
@clear_errors
def train(release: str, out: str, keypoints: str | None, resume: bool, overwrite: bool,
          **options: Any) -> None:
    """Train the paper's UNet (or the ResNet baseline) on a release; write model.pt, model.onnx,
    metrics.json and card.md (last.pt and best.pt as it goes)."""
    from conedata import train as training

    if resume and overwrite:
        raise BadInput("give --resume (continue the training in --out) or --overwrite (start "
                       "again), not both")
    if keypoints:
        options["keypoints"] = {"all": 6, "stripe": 4}.get(keypoints) or int(keypoints)
    given = {k: v for k, v in options.items() if v is not None}
    with model_errors():
        cfg = (training.resume_config(out, given) if resume
               else training.TrainConfig(**given))
        training.run(release, out, cfg, echo=click.echo, overwrite=overwrite, resume=resume)


@main.command()
@click.option("--release", type=click.Path(exists=True, file_okay=False), help="A release folder.")
@click.option("--model", "model_dir", type=click.Path(exists=True, file_okay=False),
              help="A model folder (model.onnx).")
@click.option("--split", type=click.Choice(SPLITS), default="test",
              show_default=True)
@store_option
@endpoint_option
@click.option("--predictions", is_flag=True, help="Score the store's predictions/ against its labels.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the figures here.")
@click.option("--calib", "calib_file", type=click.Path(dir_okay=False),
              help="A stereo calibration: add the depth error the keypoint error implies.")
@click.option("--calib-size", default="1280x720", show_default=True,
              help="The frames' WIDTHxHEIGHT, to pick the calibration's section.")
@clear_errors
def evaluate(release: str | None, model_dir: str | None, split: str, store_url: str,
             endpoint_url: str | None, predictions: bool, json_path: str | None,
             calib_file: str | None, calib_size: str) -> None:
    """The paper's metrics for a model on a release split (and rotated), or --predictions in a store."""
    from conedata import evaluate as evaluation

    camera = None
    if calib_file:
        from conedata.calib import CalibrationError, load_calibration

        try:
            w, h = (int(v) for v in calib_size.lower().split("x"))
            camera = load_calibration(calib_file, (w, h))
        except ValueError as e:  # CalibrationError, or a size that is not WxH
            raise BadInput(str(e) if isinstance(e, CalibrationError)
                           else f"--calib-size is WIDTHxHEIGHT, got {calib_size!r}") from None

    with model_errors():
        if predictions:
            from conedata.storage import open_store
            from conedata.trained_on import trained_on

            # --model (its card names its release) or --release: leave its train crops out.
            result, text = evaluation.evaluate_store(open_store(store_url, endpoint_url,
                                                                existing=True),
                                                     trained_on(model_dir, release))
        elif release and model_dir:
            from conedata.storage import open_store

            # A --store given (not the default): its crops/ records tag the hard cases.
            tags = click.get_current_context().get_parameter_source("store_url") \
                != click.core.ParameterSource.DEFAULT
            result, text = evaluation.evaluate_release(
                release, model_dir, split,
                store=open_store(store_url, endpoint_url, existing=True) if tags else None)
        else:
            raise BadInput("give --release and --model, or --store with --predictions")
    if camera is not None:
        cost, more = evaluation.depth_cost(result["overall"]["rmse"], camera,
                                           None if predictions else result.get("size"))
        result["depth_cost"] = cost
        text += "\n" + more
    click.echo(text)
    if json_path:
        with open(json_path, "w") as f:
            json.dump(result, f, indent=2, allow_nan=False)
            f.write("\n")


@main.command("localize")
@click.option("--frames", required=True, help="A folder with left/ and right/ frames.")
@click.option("--calib", "calib_file", required=True, help="ZED .conf or OpenCV stereo YAML.")
@click.option("--model", "model_dir", help="A model folder (model.onnx).")
@click.option("--boxes", help="YOLO txt boxes of the left frames [the truth's, else FRAMES/boxes].")
@click.option("--method", type=click.Choice(["keypoints", "robust", "box", "sift"]),
              default="robust", show_default=True)
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="cones.jsonl")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False), help="A row per cone.")
@click.option("--truth", type=click.Path(dir_okay=False), help="A demo's truth.jsonl: evaluate.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="The evaluation.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), help="Plots go here.")
@click.option("--extrinsic", help="The left camera in the vehicle: x,y,z[,roll,pitch,yaw] (m, deg).")
@click.option("--overwrite", is_flag=True, help="Replace outputs of an earlier run.")
@clear_errors
def localize_cmd(frames: str, calib_file: str, model_dir: str | None, boxes: str | None,
                 method: str, out: str, csv_path: str | None, truth: str | None,
                 json_path: str | None, plot_dir: str | None, extrinsic: str | None,
                 overwrite: bool) -> None:
    """Cones in 3D from stereo frames: a ConeArrayWithCovariance-shaped line per frame."""
    from conedata.calib import CalibrationError
    from conedata.localize import command
    from conedata.localize.run import LocalizeError

    with model_errors():
        try:
            _, text = command.run(frames, calib_file, model_dir, boxes=boxes, method=method,
                                  out=out, csv_path=csv_path, truth=truth, json_path=json_path,
                                  plot_dir=plot_dir, extrinsic=extrinsic, overwrite=overwrite)
        except (LocalizeError, CalibrationError) as e:
            raise BadInput(str(e)) from None
    click.echo(text)


# ---- the labeling app: serve, users --------------------------------------------------------


@main.command()
@store_option
@endpoint_option
@click.option("--host", default="127.0.0.1", show_default=True, envvar="CONEDATA_HOST",
              help="Address to bind.")
@click.option("--port", type=click.IntRange(0, 65535), default=5000, show_default=True,
              envvar="CONEDATA_PORT")
@click.option("--users", "users_file", type=click.Path(dir_okay=False, readable=False),
              envvar="CONEDATA_USERS", help="Users file made by `conedata users add`.")
@click.option("--no-auth", is_flag=True, envvar="CONEDATA_NO_AUTH",
              help="No logins, labelers type a name (loopback only).")
@click.option("--workers", type=click.IntRange(1, 64), default=2, show_default=True,
              envvar="CONEDATA_WORKERS")
@click.option("--threads", type=click.IntRange(1, 256),
              help="Threads per worker [default: 2 on a folder store, 16 on S3].")
@click.option("--behind-proxy", is_flag=True, envvar="CONEDATA_BEHIND_PROXY",
              help="A TLS proxy in front: trust its X-Forwarded-* headers, Secure cookies.")
@click.option("--overlap", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Fraction of crops (stable, by hash) labelled a second time, blind.")
@click.option("--gold-rate", type=click.FloatRange(0, 1), default=0.05, show_default=True,
              help="Share of each labeler's crops that are gold crops (when gold/ has any).")
@click.option("--access-log", is_flag=True, help="Log every request to stdout.")
@click.option("--debug", is_flag=True, help="Flask's development server instead of gunicorn.")
@click.option("--order", type=click.Choice(["name", "uncertain"]), default="name",
              show_default=True, help="uncertain: crops with the least confident predictions first.")
@clear_errors
def serve(store_url: str, endpoint_url: str | None, host: str, port: int,
          users_file: str | None, no_auth: bool, workers: int, threads: int | None,
          behind_proxy: bool, overlap: float, gold_rate: float, access_log: bool,
          debug: bool, order: str) -> None:
    """Serve the labeling app on http://HOST:PORT (gunicorn, WORKERS processes)."""
    from pathlib import Path

    from app.errors import ConfigError
    from app.serve import app_config, bind, default_threads, run
    from conedata.storage import open_store

    try:
        config = app_config(store=store_url, endpoint_url=endpoint_url, users=Path(users_file) if users_file else None,
                            no_auth=no_auth, host=host, behind_proxy=behind_proxy)
        open_store(store_url, endpoint_url, existing=True)  # before any worker starts
        listener = bind(host, port)  # a busy port in one line; --port 0: the port it got
    except ConfigError as e:
        raise BadInput(str(e)) from None
    config.update(OVERLAP=overlap, GOLD_RATE=gold_rate, ORDER=order)
    threads = threads or default_threads(store_url)
    port = listener.getsockname()[1]
    click.echo(f"serving {store_url} on http://{f'[{host}]' if ':' in host else host}:{port} "
               f"({'debug' if debug else f'{workers} workers x {threads} threads'}, "
               f"{'no auth' if no_auth else f'users from {users_file}'})")
    run(config, listener=listener, workers=workers, threads=threads, debug=debug,
        access_log=access_log)


@main.group()
def users() -> None:
    """Manage the labeling app's users file."""


users_file_option = click.option(
    "--users", "users_file", type=click.Path(dir_okay=False),
    default="users.json", show_default=True, envvar="CONEDATA_USERS")


@users.command("add")
@click.argument("name")
@click.option("--role", type=click.Choice(ROLES), default=LABELER,
              show_default=True)
@users_file_option
@click.password_option(envvar="CONEDATA_PASSWORD", prompt="Password (at least 8 characters)",
                       help="At least 8 characters; prompted for when not given.")
@clear_errors
def users_add(name: str, role: str, users_file: str, password: str) -> None:
    """Add a user (or set their role and password of at least 8 characters); passwords are
    stored hashed."""
    from pathlib import Path

    from app.auth import add_user

    new = add_user(Path(users_file), name, password, role)
    click.echo(f"{'added' if new else 'updated'} {name} ({role}) in {users_file}")


@users.command("remove")
@click.argument("name")
@users_file_option
@clear_errors
def users_remove(name: str, users_file: str) -> None:
    """Remove a user; their sessions end at their next request."""
    from pathlib import Path

    from app.auth import remove_user

    if not Path(users_file).is_file():
        raise BadInput(f"users file {users_file} does not exist")
    if not remove_user(Path(users_file), name):
        raise BadInput(f"no user {name!r} in {users_file}")
    click.echo(f"removed {name} from {users_file}")


@users.command("list")
@users_file_option
@clear_errors
def users_list(users_file: str) -> None:
    """List the users and their roles."""
    from pathlib import Path

    from app.auth import read_users

    path = Path(users_file)
    if not path.is_file():
        raise BadInput(f"users file {users_file} does not exist; make it with "
                               f"`conedata users add NAME --users {users_file}`")
    for name, user in sorted(read_users(path).items()):
        click.echo(f"{name}\t{user['role']}")


if __name__ == "__main__":
    main()
