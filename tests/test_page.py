"""report/page.py: the self-contained HTML page, its files, escaping and atomic writes."""

import os
from datetime import datetime, timezone
from pathlib import Path

import pytest

import volatility
from volatility.report.page import Report, referenced_files

PNG = b"\x89PNG\r\n\x1a\n"


def files(folder: Path, *names: str) -> Path:
    for name in names:
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(PNG)
    return folder


def full_report() -> Report:
    report = Report(title="Volatility <of> runs & co", intro="First paragraph.\n\nSecond one.",
                    generated=datetime(2026, 12, 14, 16, 0, 0, tzinfo=timezone.utc))
    report.section("Figure 6: N_e = 1", text="Single networks.")
    report.figure("fig6a.png", caption="max_a Q")
    report.figure("sub dir/fig #2.png", caption="a path to be quoted")
    report.video("movie.mp4", caption="an episode")
    report.video("swing.gif", caption="a loop")
    report.link("volatility.nc", description="the data")
    report.section("Summary")
    report.table(["N_e", "mean churn", "label"], [[1, "0.3161", "a<b"], [20, "-", "c"]],
                 caption="one row per size")
    report.preformatted("  N_e  churn\n    1  0.3")
    report.commands(["volatility analyze 'runs/my runs' --window all"])
    return report


def test_a_written_page_references_exactly_its_files_and_they_round_trip(tmp_path):
    report = full_report()
    names = ["fig6a.png", "sub dir/fig #2.png", "movie.mp4", "swing.gif", "volatility.nc"]
    files(tmp_path, *names)
    path = report.write(tmp_path)
    assert path == tmp_path / "index.html"
    text = path.read_text(encoding="utf-8")
    assert report.files == names
    assert referenced_files(text) == names
    assert all((tmp_path / name).is_file() for name in referenced_files(text))
    assert 'src="sub%20dir/fig%20%232.png"' in text  # URL-quoted, so '#' is not a fragment
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["fig6a.png", "sub dir", "movie.mp4", "swing.gif", "volatility.nc", "index.html"])


def test_the_page_is_self_contained_utf8_and_has_a_footer(tmp_path):
    files(tmp_path, "fig6a.png", "sub dir/fig #2.png", "movie.mp4", "swing.gif", "volatility.nc")
    text = full_report().write(tmp_path).read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and '<meta charset="utf-8">' in text
    assert "<script" not in text and "http://" not in text and "https://" not in text
    assert "<style>" in text and "max-width: 100%" in text and "<link" not in text
    assert "Generated 2026-12-14 16:00:00 UTC" in text
    assert f"crowd-volatility {volatility.__version__}" in text
    assert '<a href="#s1">Figure 6: N_e = 1</a>' in text  # the contents; not a file
    assert "<p>First paragraph.</p>" in text and "<p>Second one.</p>" in text
    assert '<td class="number">0.3161</td>' in text and '<td class="number">-</td>' in text
    assert "<caption>one row per size</caption>" in text and "<td>a&lt;b</td>" in text


def test_text_is_escaped_everywhere(tmp_path):
    evil = '<script>alert("x")</script> & \'q\''
    report = Report(title=evil, intro=evil)
    report.section(evil, text=evil)
    report.table([evil], [[evil]], caption=evil)
    report.preformatted(evil)
    report.commands([evil])
    report.bullets([evil])
    text = report.render()
    assert "<script" not in text and "alert(&quot;x&quot;)" in text
    assert "&lt;script&gt;" in text and "&amp;" in text and "&#x27;q&#x27;" in text
    report.figure("a.png", caption=evil)
    assert 'alt="&lt;script&gt;' in report.render()


def test_gif_is_an_image_and_mp4_webm_are_videos():
    report = Report("movies")
    report.video("loop.gif")
    report.video("clip.mp4", caption="mp4")
    report.video("clip.webm")
    text = report.render()
    assert '<img src="loop.gif"' in text and "<video" in text
    assert text.count("<video controls") == 2
    assert '<source src="clip.mp4" type="video/mp4">' in text
    assert '<source src="clip.webm" type="video/webm">' in text
    assert '<img src="clip.mp4"' not in text
    with pytest.raises(ValueError, match=r"\.mp4, \.webm or \.gif"):
        report.video("clip.avi")


def test_a_missing_file_is_named_and_nothing_is_written(tmp_path):
    files(tmp_path, "fig6a.png", "movie.mp4", "swing.gif", "volatility.nc")  # not 'sub dir/...'
    (tmp_path / "index.html").write_text("old page")
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ValueError, match="sub dir/fig #2.png"):
        full_report().write(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no temporary file either
    assert (tmp_path / "index.html").read_text() == "old page"


def test_a_folder_is_not_a_file_and_a_link_may_not_leave_the_folder(tmp_path):
    (tmp_path / "page").mkdir()
    (tmp_path / "page" / "fig.png").mkdir()  # a folder named like the figure
    report = Report("x")
    report.figure("fig.png")
    with pytest.raises(ValueError, match="fig.png"):
        report.write(tmp_path / "page")
    files(tmp_path, "outside.png")
    os.symlink(tmp_path / "outside.png", tmp_path / "page" / "inside.png")
    report = Report("x")
    report.figure("inside.png")
    with pytest.raises(ValueError, match="inside.png"):
        report.write(tmp_path / "page")
    assert not (tmp_path / "page" / "index.html").exists()


@pytest.mark.parametrize("path", ["/tmp/fig.png", "../fig.png", "a/../../fig.png",
                                  "https://example.org/fig.png", "C:\\fig.png", "", "."])
def test_absolute_paths_urls_and_dotdot_are_refused_when_added(path):
    with pytest.raises(ValueError):
        Report("x").figure(path)


def test_write_replaces_the_page_atomically_with_the_folders_permissions(tmp_path):
    files(tmp_path, "fig.png")
    report = Report("first")
    report.figure("./fig.png")  # normalised to fig.png
    report.write(tmp_path, name="page.html")
    assert report.files == ["fig.png"]
    second = Report("second")
    path = second.write(tmp_path, name="page.html")
    assert "<title>second</title>" in path.read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png", "page.html"]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask
    with pytest.raises(ValueError, match="plain file name"):
        second.write(tmp_path, name="sub/page.html")


def test_a_page_without_files_can_go_into_a_new_folder(tmp_path):
    report = Report("notes only", intro="Nothing to show.")
    report.preformatted("a\nb")
    path = report.write(tmp_path / "new" / "folder")
    assert path.is_file() and referenced_files(path.read_text()) == []


def test_referenced_files_reads_src_and_href_and_skips_anchors():
    page = ('<a href="#top">top</a><img src="a%20b.png"><a href="a%20b.png">x</a>'
            '<video poster="p.png"><source src="m.webm"></video><a href="http://x.org/y">y</a>')
    assert referenced_files(page) == ["a b.png", "p.png", "m.webm", "http://x.org/y"]


def test_table_rows_must_match_the_header():
    with pytest.raises(ValueError, match="row 1 has 1 cells for 2 columns"):
        Report("x").table(["a", "b"], [[1, 2], [3]])
