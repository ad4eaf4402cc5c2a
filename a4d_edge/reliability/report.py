"""The fault campaign's results as one table (what ``a4d-edge bench faults`` prints)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def format_table(r: Mapping[str, Any]) -> str:
    rows: list[tuple[str, str]] = [("mode / model", f"{r.get('mode')} / {r.get('model')}")]

    def add(name: str, value: Any) -> None:
        rows.append((name, str(value)))

    fr = r.get("frames", {})
    for g in ("bitflip", "truncated_eoi", "foreign_declared", "trailing_bytes"):
        if g in fr:
            x = fr[g]
            add(f"frames: {g}", f"{x['served']}/{x['n']} served; {x['outcomes']}")
    if "attachments" in r:
        wrong = {k: v for k, v in r["attachments"].items() if "expected" in v}
        add("attachments (nested 100k, seq 2^63/1e30, ...)",
            f"{len(r['attachments']) - len(wrong)}/{len(r['attachments'])} refused as expected" + (
                f"; {wrong}" if wrong else ""))
    if "rois" in r:
        x = r["rois"]
        add("ROI messages fuzzed", f"{x['sent']} sent, counted {x['counted']}, "
                                   f"good frames after: {x['good_frames_answered']}/2 answered")
    amp = r.get("amplification", {})
    if amp:
        add("normal frame (publish → answer)", f"{amp['normal_frame_ms']} ms")
        for name, x in amp.get("inputs", {}).items():
            same = (f" ({x['stall_beyond_same_frame_ms']} ms beyond the same frame with one ordinary ROI)"
                    if "stall_beyond_same_frame_ms" in x else "")
            add(f"amplification: {name}",
                f"{x.get('refused_as')}{' ' + str(x['boxes_refused']) if x.get('boxes_refused') else ''}; "
                f"stall {x.get('stall_ms')} ms beyond a normal frame{same}, "
                f"peak +{x.get('peak_mb_above_steady')} MB")
    st = r.get("amplification_stream")
    if st:
        w, wo = st["with"], st["without"]
        add("30 Hz stream of good frames: answered", f"{w['good_answered']}/{w['good_sent']} with an "
            f"amplification input every 0.5 s ({w['amplification_inputs']} inputs), "
            f"{wo['good_answered']}/{wo['good_sent']} without")
    if "bad_bundles" in r:
        x = r["bad_bundles"]
        add("malformed bundles", f"{x['accepted']} accepted of {x['sent']} ({x['acked']} acked: {x['reasons']})")
    if "burst" in r:
        x = r["burst"]
        add(f"burst of {x['sent']} valid bundles", f"{x['acked']} acked ({x['accepted']} accepted, {x['reasons']}), "
                                                  f"{x['unacked']} without ack; newest active: {x['newest_active']}")
    if "flood" in r:
        x = r["flood"]
        add(f"mixed flood of {x['sent']} inputs", f"received {x['received']} = served {x['served']} + errors "
                                                  f"{x['errors']} + stale {x['stale']}: "
                                                  f"{'holds' if x['identity'] else 'BROKEN'}")
    if "swaps" in r:
        x = r["swaps"]
        add(f"hot-swaps under 30 Hz ({x['swaps']})", f"{x['accepted']} accepted, {x['frames_lost']} frames lost, "
                                                     f"{x['frames_answered']}/{x['frames_sent']} answered")
    if "kill9" in r:
        x = r["kill9"]
        add(f"kill -9 rounds ({x['rounds']})", f"{x['corrupt_state']} corrupt state, {x['acked_but_lost']} "
                                               f"acked-but-lost ({x['acked_before_kill']} acked before a kill)")
    if "router" in r:
        x = r["router"]
        add("router restart: answered again after",
            ", ".join(f"{q['reconnect_s']} s (liveliness {'back' if q['liveliness_back'] else 'MISSING'})"
                      for q in x["rounds"]))
    if "stderr" in r:
        x = r["stderr"]
        add("stderr lines, decoder-noisy inputs", f"before (inherit) {x['inherit']['raw_stderr_lines']} raw lines; "
                                                  f"after (log) {x['log']['raw_stderr_lines']} raw, "
                                                  f"{x['log']['native_lines_logged']} through logging "
                                                  f"({x['log']['native_log_records']} records at INFO+)")
    if "main_stderr_raw_lines" in r:
        add("stderr lines, whole campaign (main runtime)",
            f"{r['main_stderr_raw_lines']} raw; {r.get('main_native_stderr', {})} through logging; "
            f"{r.get('main_tracebacks', 0)} tracebacks")
    peer = r.get("peer", {})
    if "skipped" in peer:
        add("discovery peer", f"not run: {peer['skipped']}")
    if "malformed" in peer:
        x = peer["malformed"]
        add("discovery peer: malformed uncertain", f"{x['rejected']}/{x['sent']} refused, "
                                                   f"{x['stored']} stored of {x['good_sent']} good")
    att = peer.get("attacks", {})
    if "bombs" in att:
        x = att["bombs"]
        add("discovery peer: JPEG bombs (20000², 65500²)",
            f"{x['rejected_too_large']}/{x['sent']} rejected_too_large, peak RSS +{x['peak_rss_delta_mb']} MB, "
            f"next crop stored {x['good_crop_stored_after_s']} s after the first bomb was sent")
    if "forged_acks" in att:
        x = att["forged_acks"]
        add("discovery peer: forged acks", f"{x['refused']}/{x['sent']} refused, fleet unchanged: "
                                           f"{x['fleet_unchanged']}")
    if "ack_flood" in att:
        x = att["ack_flood"]
        add(f"discovery peer: flood of {x['acks']} acks", f"{x['crops_stored']}/{x['crops_sent']} crops among them "
                                                           f"stored, crop queue full {x['intake_queue_full']}, "
                                                           f"ack queue full {x['ack_queue_full']}")
    if "huge_numbers" in att:
        x = att["huge_numbers"]
        add("discovery peer: 10^30 in seq/stamp/object/version", f"{x['rejected_bad_attachment']}/{x['sent']} "
                                                                 f"rejected_bad_attachment, {x['intake_failed']} "
                                                                 "intake_failed")
    for i, x in enumerate(peer.get("kill9", [])):
        add(f"discovery peer: kill -9 mid-write #{i + 1}", f"{x['reported']} reported, {x['in_store']} in store, "
                                                           f"integrity {x['integrity']}, {x['lost']} lost")
    pv = r.get("peer_vlm", {})
    if "skipped" in pv:
        add("discovery peer: flapping VLM", f"not run: {pv['skipped']}")
    for x in [*pv.get("modes", []), *([pv["back"]] if "back" in pv else [])]:
        add(f"flapping VLM: {x['mode']} ({x['sent']} crops sent)",
            "peer DOWN" if x.get("peer_alive") is False else
            f"{x['stored']} stored, {x['labels']} labels, {x['server_requests']} requests reached the server, "
            f"client errors {x['client_failures'] or 'none'}"
            + (f"; tokens counted {x['tokens']}, usage clamped {x['usage_clamped']}" if "tokens" in x else ""))
    if "sent" in pv:
        recovered = (f"labels resumed {pv['recovered_s']} s after the server came back" if pv.get("recovered")
                     else "labels did NOT resume")
        add("flapping VLM: overall",
            f"peer {'up' if pv.get('peer_alive') else 'DOWN'} (exit {pv.get('peer_exit')}, "
            f"{pv.get('peer_tracebacks', 0)} tracebacks); {pv.get('stored')}/{pv['sent']} crops stored "
            f"(in every mode: {pv.get('stored_in_every_mode')}), {pv.get('labels')} labels on "
            f"{pv.get('labelled_crops')} crops; oracle errors {pv.get('oracle_failures')}; {recovered}")
    pc = r.get("peer_console", {})
    if "skipped" in pc:
        add("discovery console", f"not run: {pc['skipped']}")
    if "slowloris" in pc:
        x = pc["slowloris"]
        add(f"console: {x['half_open']} half-open sockets", f"{x['real_ok']}/{x['real_requests']} logged-in requests "
                                                            f"200; {x['dropped_by_server']} dropped by the server "
                                                            f"within {x['dropped_within_s']} s (head timeout "
                                                            f"{x['header_timeout_s']} s)")
    if "guesses" in pc:
        x = pc["guesses"]
        add(f"console: {x['sent']} parallel wrong secrets", f"{x['checked_401']} checked (401), {x['refused_429']} "
                                                            f"429 in {x['s']} s; right secret from another address: "
                                                            f"HTTP {x['right_secret_elsewhere']}")
    if "chunked" in pc:
        x = pc["chunked"]
        add("console: chunked 150 MB body", f"HTTP {x['status']} after the client sent {x['client_sent_mb']} MB; "
                                            f"peak RSS +{x['peak_rss_delta_mb']} MB")
    if "huge_ids" in pc:
        add("console: ids beyond 63 bits", ", ".join(f"{k} → {v}" for k, v in pc["huge_ids"].items()))
    if r.get("failed"):
        add("phases that failed", r["failed"])
    if r.get("skipped"):
        add("phases skipped (budget)", r["skipped"])
    add("campaign time", f"{r.get('total_s')} s ({r.get('phase_s')})")
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
