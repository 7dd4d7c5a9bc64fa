"""``dus fly``, ``dus track``: simulated drone flights over a catalog, and tracking them
(:mod:`localize.flight`, :mod:`localize.track`, :mod:`catalog.flights`)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.files import dumps_json

from .options import (
    FiniteFloat,
    catalog_option,
    out_dir_option,
    output_option,
    overwrite_option,
    progress_printer,
    quiet_option,
    seed_option,
)


@click.command("fly")
@catalog_option
@click.option("--path", "path_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="GeoJSON LineString (lon/lat) to fly along.")
@click.option("--random", "random_path", is_flag=True, help="Fly a random path through up to three districts.")
@click.option("--altitude", type=FiniteFloat(min=0, min_open=True), default=333.0, show_default=True,
              help="Height above the ground, m.")
@click.option("--fov", type=FiniteFloat(0, 180, min_open=True, max_open=True), default=94.0, show_default=True,
              help="Field of view across the frame, degrees.")
@click.option("--frame-px", "size_px", type=click.IntRange(64, 4096), default=640, show_default=True,
              help="Frame edge, px.")
@click.option("--frames", type=click.IntRange(2, 100_000), required=True, help="Frames to take.")
@click.option("--speed", type=FiniteFloat(min=0, min_open=True), default=None,
              help="Ground speed, m/s [default: the frames spread over the whole path].")
@click.option("--rate", type=FiniteFloat(min=0, min_open=True), default=1.0, show_default=True,
              help="Frames per second.")
@click.option("--no-faults", is_flag=True, help="A perfect flight: no compass, altimeter, tilt, blur or exposure "
              "faults.")
@seed_option
@out_dir_option("Flight folder to write (frames, cameras.csv, poses.geojson, flight.json).")
@overwrite_option
@quiet_option
def fly_cmd(root, path_file, random_path, altitude, fov, size_px, frames, speed, rate, no_faults, seed, out_dir,
            overwrite, quiet):
    """Render a drone flight from the catalog's query maps: frames, the drone's readings, the truth."""
    import numpy as np

    from geotiles.files import check_not_input
    from localize.flight import Camera, Faults, FlightPlan, flight_files, fly, read_path
    from localize.flight import random_path as make_path

    from ..flights import query_maps
    from ..store import DistrictCatalog

    if (path_file is None) == (not random_path):
        raise click.UsageError("give exactly one of --path and --random")
    camera = Camera(altitude_m=altitude, fov_deg=fov, size_px=size_px)
    cat = DistrictCatalog.open(root)
    check_not_input(flight_files(out_dir), [path_file, *cat.files()])
    maps = query_maps(cat)
    try:
        area = cat.flight_area()
        path = read_path(path_file) if path_file else make_path(maps, np.random.default_rng([seed, 0]), area=area)
        plan = FlightPlan(path=path, frames=frames, speed_mps=speed, rate_hz=rate, camera=camera,
                          faults=Faults.none() if no_faults else Faults(), seed=seed)
        s = fly(plan, maps, out_dir, overwrite=overwrite, progress=progress_printer(quiet), area=area)
    finally:
        for m in maps.values():
            m.close()
    click.echo(s.line())


@click.command("track")
@click.argument("flight_dir", type=click.Path(file_okay=False, path_type=Path))
@catalog_option
@click.option("--refine", is_flag=True, help="Metre level: end each search with the fine stage (block2 maps "
              "of the reference map) [default: the block3 registration only].")
@click.option("--heading-tolerance", "heading_tolerance_deg", type=FiniteFloat(0, 180), default=10.0,
              show_default=True, help="Compass error searched when lost, degrees.")
@click.option("--min-confidence", type=FiniteFloat(0, 1), default=0.5, show_default=True,
              help="An answer counts as a fix at or above this confidence.")
@click.option("--single-frame", is_flag=True, help="Also localize every frame on its own, to compare "
              "(about doubles the time).")
@output_option
@overwrite_option
@quiet_option
def track_cmd(flight_dir, root, refine, heading_tolerance_deg, min_confidence, single_frame, output, overwrite,
              quiet):
    """Localize every frame of FLIGHT_DIR from its frames and readings, fused over time.

    Writes OUTPUT (.geojson: the track and a point per frame), and beside it OUTPUT.csv,
    OUTPUT-errors.png, OUTPUT-map.png and OUTPUT-summary.json.
    """
    from geotiles.files import check_not_input, check_output_path
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.errors import FlightError
    from localize.flight import flight_files, read_flight
    from localize.queries import gsd_from_camera
    from localize.track import Tracker, TrackOptions, summarize, track_flight
    from localize.trackreport import track_outputs, write_track

    from ..build import INDEX_PARAMS
    from ..flights import (
        FlightLocators,
        choose_stores,
        classifier_path,
        reference_maps,
        store_windows,
    )
    from ..store import DistrictCatalog

    check_output_path(output, overwrite)
    if output.suffix.lower() not in (".geojson", ".json"):
        raise click.UsageError("--output must be a .geojson file")
    cat = DistrictCatalog.open(root)
    outputs = track_outputs(output)
    for out in outputs:
        check_output_path(out, overwrite)
    check_not_input(outputs, [*flight_files(flight_dir), *cat.files()])
    maps = reference_maps(cat)  # checked before the work: a map gone is one line now, not after every frame
    flight = read_flight(flight_dir)
    # each frame's footprint picks each district's store; frames no store fits are refused up front
    windows = store_windows(cat)
    choose_stores(windows, max(gsd_from_camera(r.altitude_m, r.fov_deg, 1) for r in flight.readings) * flight.frame_px)
    model = classifier_path(cat)
    clf = DistrictClassifier.load(model) if model else None
    opts = TrackOptions(heading_tolerance_deg=heading_tolerance_deg, min_confidence=min_confidence,
                        single_frame=single_frame)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"])
    with FlightLocators(windows, backbone, clf, refine=True, fine=refine) as locators:
        tracker = Tracker(locators, opts)
        frames = track_flight(flight, locators, opts, progress=progress_printer(quiet), tracker=tracker)
    if tracker.refusals and all(f.confidence is None for f in frames):
        raise FlightError(f"no frame could be searched: {tracker.refusals.most_common(1)[0][0]}")
    for why, n in tracker.refusals.most_common():
        click.echo(f"warning: {n} searches skipped: {why}", err=True)
    summary = summarize(frames)
    write_track(frames, summary, output, maps)
    click.echo(dumps_json({k: v for k, v in summary.to_dict().items()
                           if k in ("frames", "tracked", "fixes", "converged_at", "district_accuracy",
                                    "district_accuracy_after", "error_m",
                                    "wrong", "coverage95", "single_error_m", "seconds_per_frame")}))


COMMANDS = (fly_cmd, track_cmd)
