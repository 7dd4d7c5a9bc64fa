"""``dus fly``, ``dus track``: simulated drone flights over a catalog, and tracking them
(:mod:`localize.flight`, :mod:`localize.track`, :mod:`catalog.flights`)."""

from __future__ import annotations

from pathlib import Path

import click

from geotiles.files import dumps_json

from .options import (
    FiniteFloat,
    backbone_run_options,
    catalog_option,
    existing_file,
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
@click.option("--bank-deg", type=FiniteFloat(1, 75), default=30.0, show_default=True,
              help="The bank angle of the turns at the path's waypoints, degrees: a coordinated turn of radius "
                   "v^2 / (g tan(bank)), tighter where a leg is too short for it.")
@click.option("--no-faults", is_flag=True, help="A perfect flight: no compass, altimeter, tilt, blur or exposure "
              "faults.")
@click.option("--pitch-deg", type=FiniteFloat(-60, 60), default=0.0, show_default=True,
              help="The gimbal's pitch off nadir towards the frame's top, degrees.")
@click.option("--pitch-jitter-deg", type=FiniteFloat(0, 60), default=0.0, show_default=True,
              help="How far the pitch jitters either side from frame to frame, degrees (the telemetry reports it).")
@click.option("--distortion", type=FiniteFloat(-0.5, 0.5), default=0.0, show_default=True,
              help="The lens's radial distortion k1 (OpenCV's; negative is barrel): frames are recorded through "
                   "it and its calibration.yaml written beside them.")
@click.option("--video", "video_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the frames as a video (.mp4: H.264 where the codecs have it, else MPEG-4) with a "
                   "DJI-style .SRT beside it.")
@click.option("--photos", "photos_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Also write the frames as JPEGs in this folder, their readings in DJI-style XMP and EXIF.")
@seed_option
@out_dir_option("Flight folder to write (frames, cameras.csv, poses.geojson, flight.json).")
@overwrite_option
@quiet_option
def fly_cmd(root, path_file, random_path, altitude, fov, size_px, frames, speed, rate, bank_deg, no_faults, pitch_deg,
            pitch_jitter_deg, distortion, video_path, photos_dir, seed, out_dir, overwrite, quiet):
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
    videos = []
    if video_path is not None:
        from geotiles.files import check_output_path
        from localize.footage import VIDEO_SUFFIXES

        if video_path.suffix.lower() not in VIDEO_SUFFIXES:
            raise click.UsageError(f"--video must end in one of {', '.join(VIDEO_SUFFIXES)}")
        videos = [video_path, video_path.with_suffix(".SRT")]
        for v in videos:
            check_output_path(v, overwrite)
    if photos_dir is not None and photos_dir.exists() and any(photos_dir.iterdir()) and not overwrite:
        raise click.UsageError(f"{photos_dir} is not empty (use --overwrite to replace the photos there)")
    check_not_input(flight_files(out_dir) + videos + ([photos_dir] if photos_dir else []), [path_file, *cat.files()])
    maps = query_maps(cat)
    try:
        area = cat.flight_area()
        path = read_path(path_file) if path_file else make_path(maps, np.random.default_rng([seed, 0]), area=area)
        plan = FlightPlan(path=path, frames=frames, speed_mps=speed, rate_hz=rate, camera=camera,
                          faults=Faults.none() if no_faults else Faults(), seed=seed, pitch_deg=pitch_deg,
                          pitch_jitter_deg=pitch_jitter_deg, bank_deg=bank_deg)
        lens = None
        if distortion:
            from localize.lens import Calibration

            lens = Calibration.pinhole(size_px, size_px, fov, (distortion, 0.0, 0.0, 0.0, 0.0))
        s = fly(plan, maps, out_dir, overwrite=overwrite, progress=progress_printer(quiet), area=area, lens=lens)
    finally:
        for m in maps.values():
            m.close()
    click.echo(s.line())
    if video_path is not None:
        from localize.footage import video_codec, write_video

        srt = write_video(out_dir, video_path)
        click.echo(f"video ({video_codec()}) -> {video_path}, telemetry -> {srt}")
    if photos_dir is not None:
        from localize.footage import write_photos

        click.echo(f"{len(write_photos(out_dir, photos_dir))} photos -> {photos_dir}")


@click.command("track")
@click.argument("source")
@catalog_option
@click.option("--srt", "srt_path", type=existing_file(), default=None,
              help="A video's DJI-style telemetry [default: the .SRT beside the video, if there is one].")
@click.option("--fov", type=FiniteFloat(0, 180, min_open=True, max_open=True), default=None,
              help="Field of view across the frame, degrees (a video's, over its SRT's focal length).")
@click.option("--altitude", type=FiniteFloat(min=0, min_open=True), default=None,
              help="Height above the ground, m, where neither the telemetry nor the autopilot gives it.")
@click.option("--calibration", "calibration_path", type=existing_file(), default=None,
              help="The camera's OpenCV calibration (YAML or XML: camera_matrix, distortion_coefficients): frames "
                   "are undistorted with it [default: a flight folder's calibration.yaml, if any].")
@click.option("--pitch", "pitch_deg", type=FiniteFloat(-90, 90), default=None,
              help="The camera's pitch off nadir towards the frame's top, degrees, where the telemetry has none.")
@click.option("--refine", is_flag=True, help="Metre level: end each search with the fine stage (block2 maps "
              "of the reference map) [default: the block3 registration only].")
@click.option("--heading-tolerance", "heading_tolerance_deg", type=FiniteFloat(0, 180), default=10.0,
              show_default=True, help="Compass error searched when lost, degrees.")
@click.option("--min-confidence", type=FiniteFloat(0, 1), default=0.5, show_default=True,
              help="An answer counts as a fix at or above this confidence.")
@click.option("--single-frame", is_flag=True, help="Also localize every frame on its own, to compare "
              "(about doubles the time).")
@click.option("--mavlink", "mavlink_url", default=None, metavar="URL",
              help="Send GPS_INPUT there and read the autopilot's heading and height: udpout:HOST:PORT, "
                   "udpin:HOST:PORT, tcp:HOST:PORT, or a serial DEVICE[,BAUD].")
@click.option("--nmea", "nmea_dest", default=None, metavar="DEST",
              help="Send NMEA GGA, RMC and VTG there: udp:HOST:PORT, tcp:HOST:PORT, or a serial DEVICE[,BAUD].")
@click.option("--rate-hz", type=FiniteFloat(0, 50, min_open=True), default=5.0, show_default=True,
              help="Messages a second (autopilots expect 5 to 10).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Log every message sent: .geojsons (GeoJSON text sequence) or .csv.")
@click.option("--watch", is_flag=True, help="SOURCE is a folder being written into: take its photos as they land "
              "(until none has come for 10 s).")
@click.option("--realtime", is_flag=True, help="Take a file's frames at their own times and skip those the "
              "track cannot keep up with, as with a live camera (live sources always are).")
@click.option("--coast-s", type=FiniteFloat(min=0, min_open=True), default=5.0, show_default=True,
              help="Seconds the fixes coast on the prediction with no frame before they stop.")
@click.option("--alt-amsl", "alt_amsl_m", type=FiniteFloat(), default=None,
              help="Altitude above sea level to report, m, where neither the autopilot nor the telemetry "
                   "gives one [default: 2-D fixes].")
@click.option("--web", "web_address", default=None, metavar="[HOST:]PORT",
              help="Serve a live map that follows the track at http://HOST:PORT/ (read-only; HOST 127.0.0.1 "
                   "unless given; PORT 0 for any free one).")
@backbone_run_options
@output_option
@overwrite_option
@quiet_option
def track_cmd(source, root, srt_path, fov, altitude, calibration_path, pitch_deg, refine, heading_tolerance_deg,
              min_confidence, single_frame, mavlink_url, nmea_dest, rate_hz, log_path, watch, realtime, coast_s,
              alt_amsl_m, web_address, device, runtime, precision, output, overwrite, quiet):
    """Localize every frame of SOURCE from its frames and readings, fused over time, and send the
    fixes to an autopilot (--mavlink, --nmea) as they come.

    SOURCE is a flight folder (dus fly), a video file (with its .SRT telemetry), a folder of
    photos (JPEGs with DJI-style EXIF/XMP; --watch for one being written into), a camera index
    (0) or a stream URL. Writes OUTPUT (.geojson: the track and a point per frame), and beside it
    OUTPUT.csv, OUTPUT-errors.png, OUTPUT-map.png and OUTPUT-summary.json.
    """
    from geotiles.files import check_not_input, check_output_path
    from localize.backbones import load_backbone
    from localize.classifier import DistrictClassifier
    from localize.errors import FlightError
    from localize.flight import flight_files
    from localize.footage import VIDEO_SUFFIXES, open_footage
    from localize.lens import read_calibration
    from localize.links import MavlinkLink, MessageLog, NmeaLink
    from localize.loop import DroneLoop, LoopOptions
    from localize.track import SingleFrames, Tracker, TrackOptions, summarize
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
    outputs = track_outputs(output) + ([log_path] if log_path else [])
    for out in outputs:
        check_output_path(out, overwrite)
    path = Path(source)
    if srt_path is None and path.suffix.lower() in VIDEO_SUFFIXES:
        srt_path = next((p for p in (path.with_suffix(".SRT"), path.with_suffix(".srt")) if p.is_file()), None)
    if path.is_dir():
        inputs = flight_files(path) if (path / "cameras.csv").is_file() else [path]
    else:
        inputs = [path, srt_path]
    check_not_input(outputs, [*inputs, calibration_path, *cat.files()])
    maps = reference_maps(cat)  # checked before the work: a map gone is one line now, not after every frame
    live = None
    if web_address is not None:  # bound before the work: a port taken is one line now
        from ..livemap import LiveMap, is_loopback, live_page, parse_address

        host, port = parse_address(web_address)
        if not is_loopback(host):
            click.echo(f"warning: the live map listens on {host}, beyond this machine: anyone who can reach it "
                       "sees the drone's position", err=True)
        live = LiveMap(live_page(cat), host, port, tiles=maps)
        click.get_current_context().call_on_close(live.close)  # it stops with the command, however that ends
        click.echo(f"live map: {live.url}", err=True)
    footage = open_footage(source, srt_path, watch=watch, fov_deg=fov, altitude_m=altitude, pitch_deg=pitch_deg)
    if calibration_path is None and path.is_dir() and (path / "calibration.yaml").is_file():
        calibration_path = path / "calibration.yaml"
    calibration = None if calibration_path is None else read_calibration(calibration_path)
    windows = store_windows(cat)
    # each frame's footprint picks each district's store; frames no store fits are refused up front
    widest = footage.widest_footprint_m()
    if widest is not None:
        choose_stores(windows, widest)
    model = classifier_path(cat)
    clf = DistrictClassifier.load(model) if model else None
    opts = TrackOptions(heading_tolerance_deg=heading_tolerance_deg, min_confidence=min_confidence,
                        single_frame=single_frame)
    backbone = load_backbone(INDEX_PARAMS["backbone"], INDEX_PARAMS["weights"], device, runtime, precision)
    links, log = [], None
    try:
        if mavlink_url:
            links.append(MavlinkLink(mavlink_url))
        if nmea_dest:
            links.append(NmeaLink(nmea_dest))
        if log_path:
            log = MessageLog(log_path)
        with footage, FlightLocators(windows, backbone, clf, refine=True, fine=refine) as locators:
            tracker = Tracker(locators, opts)
            loop = DroneLoop(tracker, links, LoopOptions(rate_hz=rate_hz, realtime=realtime, coast_s=coast_s,
                                                         alt_amsl_m=alt_amsl_m, calibration=calibration),
                             log=log, autopilot=next((k for k in links if isinstance(k, MavlinkLink)), None),
                             progress=progress_printer(quiet),
                             on_frame=SingleFrames(locators, opts) if single_frame else None,
                             watchers=[live] if live is not None else [])
            result = loop.run(footage)
    finally:
        for link in links:
            link.close()
        if log is not None:
            log.close()
        if live is not None:
            live.end()
    frames = result.frames
    if tracker.refusals and all(f.confidence is None for f in frames):
        raise FlightError(f"no frame could be searched: {tracker.refusals.most_common(1)[0][0]}")
    for why, n in tracker.refusals.most_common():
        click.echo(f"warning: {n} searches skipped: {why}", err=True)
    for what, n in loop.missing.items():
        click.echo(f"warning: {n} frames skipped: no {what} yet", err=True)
    if not frames:
        raise FlightError(f"no frame of {source} was tracked")
    summary = summarize(frames)
    write_track(frames, summary, output, maps)
    doc = {k: v for k, v in summary.to_dict().items()
           if k in ("frames", "tracked", "fixes", "converged_at", "district_accuracy", "district_accuracy_after",
                    "error_m", "wrong", "coverage95", "single_error_m", "seconds_per_frame")}
    if links or log or result.realtime:
        doc["loop"] = result.summary()
    click.echo(dumps_json(doc))
    if result.stopped:
        raise FlightError(result.stopped)


COMMANDS = (fly_cmd, track_cmd)
