"""Your own photos or video -> an adele scene: ``adele-process`` (:mod:`adele.process.cli`), COLMAP through
pycolmap (:mod:`adele.process.sfm`), video frames (:mod:`adele.process.video`)."""
