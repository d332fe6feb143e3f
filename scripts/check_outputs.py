#!/usr/bin/env python3
"""Opens every FITS and HDF5 output the way astronomers' tools do, warnings as errors.

    pip install astropy h5py numpy
    python3 scripts/check_outputs.py ngc7023-out/ front.fits density.fits ...

Each FITS file must pass astropy.io.fits verify('exception') with CHECKSUM/DATASUM
checked, give an astropy.wcs.WCS without warnings, have a BUNIT/CUNITn that
astropy.units parses in the FITS format, and carry its provenance (DATE as an ISO
time, ORIGIN, HISTORY); each .h5 must open in h5py with its density and attributes,
its `wcs` attribute must parse as a FITS header, a volume must carry its provenance
(program_version, date, an absolute input_file, input_checksum) and name the unit of
every numeric attribute that has one in its `units` attribute (JSON); each .vti must
open in VTK (when the vtk module is installed, else as XML) with its density and
field data. Not run by CI (needs astropy); the Rust tests check the same properties.
"""
import json
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import astropy.units as u
import h5py
from astropy.io import fits
from astropy.time import Time
from astropy.wcs import WCS

warnings.simplefilter("error")


def check_fits(path):
    with fits.open(path, checksum=True) as hdul:
        hdul.verify("exception")
        for hdu in hdul:
            h = hdu.header
            for key in ["BUNIT"] + [f"CUNIT{i}" for i in range(1, 4)]:
                if key in h:
                    u.Unit(h[key], format="fits")
            if "CHECKSUM" not in h or "DATASUM" not in h:
                raise ValueError(f"HDU {hdu.name}: no CHECKSUM/DATASUM")
            if "CTYPE1" in h:
                WCS(h)
        h = hdul[0].header
        for key in ("DATE", "ORIGIN"):
            if key not in h:
                raise ValueError(f"no {key} card (provenance)")
        Time(h["DATE"], format="isot", scale="utc")
        if not h.get("HISTORY"):
            raise ValueError("no HISTORY (provenance)")
    return f"ok, {h.get('OBJECT', 'no OBJECT')}, {len(h['HISTORY'])} HISTORY"


# Numeric attributes that are pure numbers (no unit to name).
DIMENSIONLESS = {"albedo", "g", "shape_xyz", "luminosity_guess", "level", "sweep"}


def check_h5(path):
    with h5py.File(path, "r") as f:
        rho = f["density"][:]
        attrs = dict(f.attrs)
        text = attrs.get("wcs", "")
        if isinstance(text, bytes):
            text = text.decode()
        if text:
            WCS(fits.Header.fromstring(text, sep="\n"))
        if "axis_order" not in attrs:
            return f"ok (not a volume), density {rho.shape}"
        for key in ("program_version", "date", "input_file", "input_checksum", "units"):
            if key not in attrs:
                raise ValueError(f"no attribute {key} (provenance)")
        inp = attrs["input_file"]
        inp = inp.decode() if isinstance(inp, bytes) else inp
        if inp and not inp.startswith("synthetic") and not Path(inp).is_absolute():
            raise ValueError(f"input_file {inp!r} is not an absolute path")
        units = json.loads(attrs["units"])
        for key, value in attrs.items():
            numeric = getattr(value, "dtype", None) is not None and value.dtype.kind in "fiu"
            if numeric and key not in DIMENSIONLESS and key not in units:
                raise ValueError(f"attribute {key} has no unit in 'units'")
        rel = attrs.get("relative_quantities", "")
    return f"ok, density {rho.shape}" + (f"; relative: {rel}" if rel else "")


def check_vti(path):
    root = ET.parse(path).getroot()
    fields = [a.get("Name") for a in root.iter("DataArray")]
    for need in ("density", "star_position", "units", "length_unit"):
        if need not in fields:
            raise ValueError(f"no array {need}")
    try:
        import vtk
    except ImportError:
        return "ok (XML; no vtk module to read it with)"
    r = vtk.vtkXMLImageDataReader()
    r.SetFileName(str(path))
    r.Update()
    img = r.GetOutput()
    n = img.GetNumberOfCells()
    dens = img.GetCellData().GetArray("density")
    if dens is None or dens.GetNumberOfTuples() != n or n == 0:
        raise ValueError("VTK reads no density of one value per cell")
    fd = img.GetFieldData()
    unit = fd.GetAbstractArray("length_unit").GetValue(0)
    return f"ok (VTK {vtk.vtkVersion.GetVTKVersion()}), {img.GetDimensions()} points, {n} cells, length unit {unit}"


def main(args):
    files = []
    for a in args:
        p = Path(a)
        files += sorted(p.rglob("*")) if p.is_dir() else [p]
    bad = 0
    for p in files:
        kind = "".join(p.suffixes[-1:]).lower()
        try:
            if kind in (".fits", ".fit", ".fts"):
                print(f"{p}: {check_fits(p)}")
            elif kind == ".h5":
                print(f"{p}: {check_h5(p)}")
            elif kind == ".vti":
                print(f"{p}: {check_vti(p)}")
        except Exception as e:  # every failure is reported, then the exit code says so
            bad += 1
            print(f"{p}: FAILED: {type(e).__name__}: {e}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
