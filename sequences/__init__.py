"""Station sequences: calibrate, eol, upload. Talk to hardware only through drivers.interfaces."""
