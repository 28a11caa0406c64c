"""The sidebar UI: View3D > Sidebar > DoRA."""
