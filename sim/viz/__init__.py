"""What people look at: the Rerun recording (``recording``) and the matplotlib figures (``figures``). The only
package that imports rerun or matplotlib."""
